"""Installing what the Python packages alone do not bring: system libraries with apt (`system_packages`:
FFmpeg for torchcodec), the simulators (`simulators`: `emma-sim-setup`) and LIBERO (`libero`)."""

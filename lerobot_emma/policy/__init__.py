"""The `emma` LeRobot policy, laid out as LeRobot's own policy packages: `configuration_emma.py` (the config
LeRobot registers), `modeling_emma.py` (the policy, thin over `lerobot_emma.model`), `processor_emma.py`
(the pre/post-processing pipelines; `action_steps.py` holds their steps on actions), `refresh.py` (the
`--policy.reasoning_refresh` modes), `model_card.py`, `export_base.py` (`emma-export-base`) and
`cpu_memory.py` (glibc told to keep freed memory for CPU training)."""

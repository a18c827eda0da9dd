"""`lerobot_emma.setup.system_packages`: the Debian packages that bring the FFmpeg torchcodec loads."""

import pytest

from lerobot_emma.setup import system_packages

LDD = """\tlinux-vdso.so.1 (0x00007ffd)
\tlibtorch.so => not found
\tlibavutil.so.57 => not found
\tlibavcodec.so.59 => /lib/x86_64-linux-gnu/libavcodec.so.59 (0x00007f)
\tlibswresample.so.4 => not found
\tlibpostproc.so.56 => not found
\tlibc.so.6 => /lib/x86_64-linux-gnu/libc.so.6 (0x00007f)
"""


def test_each_ffmpeg_soname_maps_to_its_debian_package():
    wanted = ["libavcodec59", "libavutil57", "libpostproc56", "libswresample4"]
    assert system_packages.ffmpeg_packages(LDD) == wanted


def test_the_installed_torchcodec_builds_name_bookworms_ffmpeg_5_packages():
    folder = system_packages.torchcodec_dir()
    if folder is None:
        pytest.skip("torchcodec is not installed")
    choices = system_packages.ffmpeg_choices(folder)
    assert list(choices) == sorted(choices, reverse=True)  # the newest FFmpeg is tried first
    # ldd lists the direct needs (and, once they are installed, theirs: libpostproc56 with libavfilter8)
    assert {
        "libavcodec59", "libavdevice59", "libavfilter8", "libavformat59", "libavutil57", "libswresample4",
        "libswscale6",
    } <= set(choices[5])  # fmt: skip

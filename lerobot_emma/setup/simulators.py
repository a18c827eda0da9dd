"""`emma-sim-setup` (`make sim-setup`): everything the simulators need on a CPU-only Debian machine,
non-interactively.

1. System packages (Vulkan loader, OSMesa, GLFW; Mesa's Vulkan driver for its dependencies), with apt.
2. A newer software Vulkan (Mesa lavapipe from the `<codename>-backports` suite of the machine's own Debian
   source): SAPIEN needs `descriptorBindingPartiallyBound`, which bookworm's Mesa 22 lacks. The .debs are
   unpacked into `<sim-dir>/vulkan`, nothing is installed system-wide; an ICD file points the loader there.
3. `mani-skill` (with sapien) from PyPI into this venv.
4. The ManiSkill Bridge assets (the WidowX and the Bridge scenes), used where they are, never copied: from
   `--asset-dir`, else `$MS_ASSET_DIR`, else the shared folder's (`$EMMA_SHARED/data/
   maniskill_bridge_assets`) when complete, else ManiSkill's default folder (`~/.maniskill`). An explicit
   or default folder that lacks them is filled by ManiSkill's own downloader (needs the internet).
5. LIBERO (`lerobot_emma.setup.libero`) unless `--skip-libero`.
6. `<sim-dir>/env.sh` (source it) and `<sim-dir>/env.mk` (the Makefile includes it) with the variables,
   then a check that SAPIEN finds the renderer.

Each step is skipped when already done, so re-running is cheap.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path

from lerobot_emma.setup.system_packages import SetupError, apt_install, missing_packages, run
from lerobot_emma.utils.paths import shared_dir

SYSTEM_PACKAGES = ["libvulkan1", "mesa-vulkan-drivers", "vulkan-tools", "libosmesa6", "libglfw3"]
BACKPORT_PACKAGES = ["mesa-vulkan-drivers", "libdrm2", "libdrm-amdgpu1"]
MANISKILL = "mani-skill==3.0.1"
ASSET_CHECKS = ["data/robots/widowx/wx250s.urdf", "data/tasks/bridge_v2_real2sim_dataset/custom"]
# ManiSkill's asset ids of those two folders (`mani_skill.utils.assets.data.DATA_SOURCES`)
ASSET_IDS = ["widowx250s", "bridge_v2_real2sim"]
LIB_DIR = "usr/lib/x86_64-linux-gnu"


def step(message: str) -> None:
    print(f"[sim-setup] {message}", flush=True)


def install_system_packages() -> None:
    missing = missing_packages(SYSTEM_PACKAGES)
    if not missing:
        step("system packages: present")
        return
    step(f"system packages: installing {' '.join(missing)}")
    apt_install(missing)


def debian_codename() -> str:
    text = Path("/etc/os-release").read_text()
    match = re.search(r"^VERSION_CODENAME=\"?(\w+)", text, re.MULTILINE)
    if not match:
        raise SetupError("cannot read VERSION_CODENAME from /etc/os-release: is this Debian?")
    return match.group(1)


def debian_source(codename: str) -> tuple[list[str], str]:
    """URIs and keyring of the apt source that serves `codename` itself (not its security suite)."""
    paths = sorted(Path("/etc/apt/sources.list.d").glob("*.sources"))
    for path in paths:
        for stanza in path.read_text().split("\n\n"):
            fields = dict(
                line.split(":", 1) for line in stanza.splitlines() if ":" in line and not line.startswith("#")
            )
            fields = {k.strip(): v.strip() for k, v in fields.items()}
            if codename in fields.get("Suites", "").split() and "main" in fields.get("Components", ""):
                return fields["URIs"].split(), fields.get("Signed-By", "")
    sources_list = Path("/etc/apt/sources.list")
    if sources_list.exists():
        for line in sources_list.read_text().splitlines():
            parts = re.sub(r"\[[^]]*\]", "", line).split()
            if len(parts) >= 4 and parts[0] == "deb" and parts[2] == codename:
                return [parts[1]], ""
    raise SetupError(f"no apt source serving '{codename}' found under /etc/apt: cannot derive its backports")


def apt_options(apt_dir: Path) -> list[str]:
    """apt with a private source list, package lists and cache: the system's apt state stays untouched."""
    return [
        "-o", "Dir::Etc::SourceList=/dev/null",
        "-o", f"Dir::Etc::SourceParts={apt_dir / 'sources'}",
        "-o", f"Dir::State::Lists={apt_dir / 'lists'}",
        "-o", f"Dir::Cache={apt_dir / 'cache'}",
        "-o", "APT::Sandbox::User=root",
    ]  # fmt: skip


def fetch_backports(sim_dir: Path) -> Path:
    """Download and unpack the backports lavapipe; returns the unpacked prefix."""
    prefix = sim_dir / "vulkan"
    if (prefix / LIB_DIR / "libvulkan_lvp.so").is_file():
        step(f"lavapipe: present in {prefix}")
        return prefix
    codename = debian_codename()
    uris, keyring = debian_source(codename)
    apt_dir = sim_dir / "apt"
    for sub in ("sources", "lists/partial", "cache/archives/partial", "debs"):
        (apt_dir / sub).mkdir(parents=True, exist_ok=True)
    stanza = f"Types: deb\nURIs: {' '.join(uris)}\nSuites: {codename}-backports\nComponents: main\n"
    if keyring:
        stanza += f"Signed-By: {keyring}\n"
    (apt_dir / "sources" / "backports.sources").write_text(stanza)
    step(f"lavapipe: downloading {' '.join(BACKPORT_PACKAGES)} from {codename}-backports")
    run(["apt-get", *apt_options(apt_dir), "update", "-qq"])
    wanted = [f"{p}/{codename}-backports" for p in BACKPORT_PACKAGES]
    run(["apt-get", *apt_options(apt_dir), "download", "-qq", *wanted], cwd=apt_dir / "debs")
    staging = sim_dir / "vulkan.partial"
    shutil.rmtree(staging, ignore_errors=True)
    for deb in sorted((apt_dir / "debs").glob("*.deb")):
        run(["dpkg-deb", "-x", str(deb), str(staging)])
    shutil.rmtree(prefix, ignore_errors=True)
    staging.rename(prefix)  # atomic: a half-unpacked prefix never looks done
    return prefix


def write_icd(prefix: Path) -> Path:
    """The loader's ICD file for the unpacked lavapipe, with an absolute library path."""
    shipped = json.loads((prefix / "usr/share/vulkan/icd.d/lvp_icd.json").read_text())
    shipped["ICD"]["library_path"] = str(prefix / LIB_DIR / "libvulkan_lvp.so")
    icd = prefix / "lvp_icd.json"
    icd.write_text(json.dumps(shipped, indent=2) + "\n")
    return icd


def install_maniskill() -> None:
    try:
        if version("mani-skill") == MANISKILL.split("==")[1]:
            step(f"{MANISKILL}: present")
            return
    except PackageNotFoundError:
        pass
    step(f"pip: installing {MANISKILL}")
    run([sys.executable, "-m", "pip", "install", "--quiet", MANISKILL])


def missing_assets(asset_dir: Path) -> list[str]:
    return [c for c in ASSET_CHECKS if not (asset_dir / c).exists()]


def choose_asset_dir(flag: Path | None) -> Path:
    """The folder named by `--asset-dir` or `$MS_ASSET_DIR`; else the shared folder's when it is
    complete (it is read-only: never downloaded into); else ManiSkill's default."""
    named = flag or (Path(os.environ["MS_ASSET_DIR"]) if os.environ.get("MS_ASSET_DIR") else None)
    if named is not None:
        return named.expanduser().resolve()
    shared = shared_dir() / "data" / "maniskill_bridge_assets"
    if shared.is_dir() and not missing_assets(shared):
        return shared.resolve()
    return Path("~/.maniskill").expanduser()


def download_assets(asset_dir: Path) -> None:
    """ManiSkill's own downloader, non-interactive, into `asset_dir/data` (what ManiSkill reads there)."""
    env = {**os.environ, "MS_ASSET_DIR": str(asset_dir)}
    for uid in ASSET_IDS:
        step(f"ManiSkill assets: downloading {uid} into {asset_dir} (ManiSkill's downloader)")
        try:
            run([sys.executable, "-m", "mani_skill.utils.download_asset", uid, "-y"], env=env)
        except SetupError as error:
            raise SetupError(
                f"{error}\nno ManiSkill Bridge assets in {asset_dir} and the download failed: give a folder "
                "that holds data/robots/widowx with --asset-dir (or MS_ASSET_DIR)"
            ) from None


def ensure_assets(asset_dir: Path) -> None:
    """The Bridge assets in `asset_dir`, downloaded when any is missing; fails if they still are."""
    missing = missing_assets(asset_dir)
    if missing:
        step(f"ManiSkill assets: {asset_dir} lacks {', '.join(missing)}")
        download_assets(asset_dir)
        if missing := missing_assets(asset_dir):
            raise SetupError(f"after the download {asset_dir} still lacks {', '.join(missing)}")
    step(f"ManiSkill assets: {asset_dir}")


def check_renderer(env: dict[str, str]) -> None:
    probe = "import sapien; print(sapien.render.get_device_summary())"
    result = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, env={**os.environ, **env}
    )
    if result.returncode != 0 or "Supported: 1" not in result.stdout:
        raise SetupError(f"SAPIEN finds no usable Vulkan device:\n{result.stdout}{result.stderr[-2000:]}")
    step("renderer: " + result.stdout.splitlines()[0].strip())


def setup_libero(sim_dir: Path) -> dict[str, str]:
    """`lerobot_emma.setup.libero` in a child process (it installs packages, then imports them fresh), its
    progress shown as it goes; returns the variables it wrote."""
    env_file = sim_dir / "libero.env"
    cmd = [sys.executable, "-m", "lerobot_emma.setup.libero", f"--config-dir={sim_dir / 'libero'}",
           f"--env-file={env_file}"]  # fmt: skip
    if subprocess.run(cmd).returncode != 0:
        raise SetupError("LIBERO setup failed (its error is above); --skip-libero leaves LIBERO out")
    pairs = (line.split("=", 1) for line in env_file.read_text().splitlines() if "=" in line)
    return {key.strip(): value.strip() for key, value in pairs}


def write_env_files(sim_dir: Path, env: dict[str, str]) -> None:
    """`env.sh` for shells, `env.mk` for make; LD_LIBRARY_PATH keeps whatever the caller had after ours."""
    sh = ["# Written by `emma-sim-setup` (`make sim-setup`): source it to run the simulators by hand."]
    mk = ["# Written by `emma-sim-setup` (`make sim-setup`); included by the Makefile."]
    for key, value in env.items():
        if key == "LD_LIBRARY_PATH":
            sh.append(f'export {key}="{value}${{{key}:+:${key}}}"')
            mk.append(f"export {key} := {value}$(if $({key}),:$({key}))")
        else:
            sh.append(f"export {key}='{value}'")
            mk.append(f"export {key} := {value}")
    (sim_dir / "env.sh").write_text("\n".join(sh) + "\n")
    (sim_dir / "env.mk").write_text("\n".join(mk) + "\n")
    step(f"wrote {sim_dir / 'env.sh'} and {sim_dir / 'env.mk'}")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(
        prog="emma-sim-setup", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--sim-dir", type=Path, default=Path(".sim"), help="where everything is written")
    parser.add_argument(
        "--asset-dir",
        type=Path,
        help="folder containing ManiSkill's data/ (default: $MS_ASSET_DIR, the shared one, ~/.maniskill)",
    )
    parser.add_argument("--skip-apt", action="store_true", help="do not install system packages")
    parser.add_argument("--skip-libero", action="store_true", help="do not install LIBERO")
    args = parser.parse_args(argv)
    sim_dir = args.sim_dir.resolve()
    sim_dir.mkdir(parents=True, exist_ok=True)
    try:
        if not args.skip_apt:
            install_system_packages()
        prefix = fetch_backports(sim_dir)
        install_maniskill()
        asset_dir = choose_asset_dir(args.asset_dir)
        ensure_assets(asset_dir)
        env = {
            "VK_ICD_FILENAMES": str(write_icd(prefix)),
            "LD_LIBRARY_PATH": str(prefix / LIB_DIR),
            "VK_LOADER_LAYERS_DISABLE": "~implicit~",
            "MS_ASSET_DIR": str(asset_dir),
        }
        check_renderer(env)
        if not args.skip_libero:
            env |= setup_libero(sim_dir)
        write_env_files(sim_dir, env)
    except SetupError as error:
        sys.exit(f"[sim-setup] error: {error}")
    step(f"done: `source {sim_dir / 'env.sh'}` before running lerobot-eval by hand; make targets include it.")


if __name__ == "__main__":
    main()

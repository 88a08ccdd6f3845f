"""Install the peer SPH codes into their own virtual environments (benchmarks/peers/.venvs/<peer>).

    python benchmarks/peers/install.py                    # all peers
    python benchmarks/peers/install.py --peer pysph       # one (pysph, splishsplash, jaxsph)
    python benchmarks/peers/install.py --list             # what is installed, with versions
    python benchmarks/peers/install.py --peer jaxsph --force   # rebuild the venv from scratch

Each peer gets a fresh venv made from a CPython 3.11 interpreter (the one running this script if it
is 3.11, else python3.11 on PATH or under ~/.pyenv). Packages come from the package registry with
plain pip; builds run under ``nice -n 10``. A finished install writes ``.venvs/<peer>/installed.json``
(versions and the import check); ``run.py`` runs only the peers that have it. Known quirks, handled
here (see README.md):

* pysplishsplash 2.19.0 segfaults at import unless ``LD_PRELOAD=/lib/x86_64-linux-gnu/libGLdispatch.so.0``
  (from Debian's libglvnd0) is set: the import check (and every run) sets it.
* PySPH 1.0b2 is an sdist: it is built from source (about 3 minutes on 2 cores) against the venv's
  numpy 2, Cython, compyle and cyarray (``--no-build-isolation``, so the build uses what is installed).
* jax-sph 0.1.0 pins ``Requires-Python <=3.11``, which pip reads as excluding 3.11.7: its requirements
  (jax[cpu]==0.4.29, jaxlib==0.4.29, numpy<2, ...) go in first, then
  ``pip install --no-deps --ignore-requires-python jax-sph==0.1.0``.
"""

from __future__ import annotations

import argparse
import glob
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
VENVS = HERE / ".venvs"
GL_PRELOAD = "/lib/x86_64-linux-gnu/libGLdispatch.so.0"

# Each peer: interpreter version, pip steps (lists of pip arguments, in order), the import check,
# the distributions whose versions are recorded, and extra environment for the check.
PEERS: dict[str, dict] = {
    "splishsplash": {
        "python": "3.11",
        "steps": [["pysplishsplash==2.19.0", "numpy"]],
        "check": "import pysplishsplash as sph; import pysplishsplash.Utilities.SceneLoaderStructs; print('ok')",
        "dists": ["pysplishsplash", "numpy"],
        "env": {"LD_PRELOAD": GL_PRELOAD},
    },
    "pysph": {
        "python": "3.11",
        "steps": [
            # build and run-time requirements of pysph 1.0b2 (its pyproject's build-system table)
            ["numpy>=2.0,<3", "Cython>=3", "compyle>=0.8", "cyarray", "mako", "pytools", "Beaker",
             "setuptools>=42", "wheel"],
            ["--no-build-isolation", "--no-binary", "pysph", "pysph==1.0b2"],
        ],
        "check": "import pysph, pysph.base.kernels, pysph.sph.scheme; import compyle; print('ok', pysph.__version__)",
        "dists": ["pysph", "numpy", "Cython", "compyle", "cyarray"],
        "env": {},
    },
    "jaxsph": {
        "python": "3.11",
        "steps": [
            ["jax[cpu]==0.4.29", "jaxlib==0.4.29", "numpy<2", "scipy<1.14", "absl-py>=2.1.0", "h5py>=3.9.0",
             "jraph>=0.0.6.dev0", "matscipy>=0.8.0", "omegaconf>=2.3.0", "pandas>=2.1.4", "pyvista>=0.42.2"],
            ["--no-deps", "--ignore-requires-python", "jax-sph==0.1.0"],
        ],
        "check": ("import jax; jax.config.update('jax_platforms', 'cpu'); import jax_sph, jax_sph.solver, "
                  "jax_sph.simulate, jax_sph.case_setup, jax_sph.integrator; print('ok', jax.__version__)"),
        "dists": ["jax-sph", "jax", "jaxlib", "numpy", "scipy"],
        "env": {"JAX_PLATFORMS": "cpu"},
    },
}


def venv_dir(peer: str) -> Path:
    return VENVS / peer


def venv_python(peer: str) -> Path:
    return venv_dir(peer) / "bin" / "python"


def installed_info(peer: str) -> dict | None:
    """The ``installed.json`` of a finished install, or ``None``."""
    marker = venv_dir(peer) / "installed.json"
    if not (marker.is_file() and venv_python(peer).exists()):
        return None
    try:
        return json.loads(marker.read_text())
    except (OSError, ValueError):
        return None


def peer_env(peer: str) -> dict[str, str]:
    """Environment for running a peer's venv python (its quirks' variables included)."""
    env = dict(os.environ)
    env.pop("PYTHONPATH", None)
    env.pop("VIRTUAL_ENV", None)
    env.update(PEERS[peer]["env"])
    env["PATH"] = f"{venv_dir(peer) / 'bin'}{os.pathsep}{env.get('PATH', '')}"
    return env


def find_interpreter(version: str) -> str:
    if f"{sys.version_info.major}.{sys.version_info.minor}" == version:
        base = getattr(sys, "_base_executable", None) or sys.executable
        if base and Path(base).exists():
            return base
    for cand in [shutil.which(f"python{version}")] + sorted(
            glob.glob(os.path.expanduser(f"~/.pyenv/versions/{version}.*/bin/python{version}")), reverse=True):
        if not cand:
            continue
        try:
            out = subprocess.run([cand, "-c", "import sys; print('%d.%d' % sys.version_info[:2])"],
                                 capture_output=True, text=True, timeout=30)
        except (OSError, subprocess.TimeoutExpired):
            continue
        if out.returncode == 0 and out.stdout.strip() == version:
            return cand
    raise RuntimeError(f"no CPython {version} interpreter found (tried python{version} and ~/.pyenv/versions)")


def _run(cmd: list[str], *, env: dict | None = None, log) -> None:
    line = " ".join(cmd)
    print(f"  $ {line}", flush=True)
    log.write(f"\n$ {line}\n")
    log.flush()
    proc = subprocess.run(["nice", "-n", "10", *cmd], env=env, stdout=log, stderr=subprocess.STDOUT)
    if proc.returncode != 0:
        raise RuntimeError(f"command failed (exit {proc.returncode}): {line}")


def dist_versions(peer: str, dists: list[str]) -> dict[str, str | None]:
    code = ("import json, sys\nfrom importlib.metadata import version, PackageNotFoundError\nout = {}\n"
            "for d in sys.argv[1:]:\n    try: out[d] = version(d)\n    except PackageNotFoundError: out[d] = None\n"
            "print(json.dumps(out))")
    proc = subprocess.run([str(venv_python(peer)), "-c", code, *dists], capture_output=True, text=True,
                          env=peer_env(peer), timeout=120)
    return json.loads(proc.stdout) if proc.returncode == 0 else {}


def install(peer: str, *, force: bool = False) -> dict:
    spec = PEERS[peer]
    vdir = venv_dir(peer)
    if force and vdir.exists():
        shutil.rmtree(vdir)
    if installed_info(peer) is not None and not force:
        print(f"{peer}: already installed ({vdir}); --force to reinstall")
        return installed_info(peer)
    VENVS.mkdir(parents=True, exist_ok=True)
    log_path = VENVS / f"{peer}-install.log"
    t0 = time.perf_counter()
    with open(log_path, "w") as log:
        if not venv_python(peer).exists():
            interp = find_interpreter(spec["python"])
            print(f"{peer}: creating venv with {interp}")
            _run([interp, "-m", "venv", str(vdir)], log=log)
        env = peer_env(peer)
        pip = [str(venv_python(peer)), "-m", "pip", "install", "--disable-pip-version-check"]
        _run(pip + ["-q", "--upgrade", "pip"], env=env, log=log)
        for step in spec["steps"]:
            _run(pip + step, env=env, log=log)
        print(f"{peer}: import check")
        check = subprocess.run([str(venv_python(peer)), "-c", spec["check"]], env=env, capture_output=True,
                               text=True, timeout=600)
        log.write(f"\n$ import check\n{check.stdout}{check.stderr}\n")
        if check.returncode != 0 or "ok" not in check.stdout:
            raise RuntimeError(f"{peer}: import check failed (exit {check.returncode}); see {log_path}\n"
                               f"{check.stderr[-2000:]}")
    info = {"peer": peer, "python": subprocess.run([str(venv_python(peer)), "-c", "import sys; print(sys.version)"],
                                                   capture_output=True, text=True).stdout.strip(),
            "versions": dist_versions(peer, spec["dists"]), "env": spec["env"],
            "install_s": round(time.perf_counter() - t0, 1), "import_check": check.stdout.strip()}
    tmp = vdir / "installed.json.tmp"
    tmp.write_text(json.dumps(info, indent=2))
    os.replace(tmp, vdir / "installed.json")
    print(f"{peer}: installed in {info['install_s']:.0f} s: {info['versions']}")
    return info


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--peer", action="append", choices=sorted(PEERS),
                        help="peer to install (repeatable); default all")
    parser.add_argument("--force", action="store_true", help="delete and rebuild the venv")
    parser.add_argument("--list", action="store_true", help="show what is installed and exit")
    args = parser.parse_args(argv)
    peers = args.peer or list(PEERS)
    if args.list:
        for p in peers:
            info = installed_info(p)
            print(f"{p}: " + (f"installed, {info['versions']}" if info else "not installed"))
        return 0
    failed = []
    for p in peers:
        if p == "splishsplash" and not Path(GL_PRELOAD).exists():
            print(f"warning: {GL_PRELOAD} is missing (Debian: apt-get install libglvnd0); "
                  "pysplishsplash will segfault at import without it")
        try:
            install(p, force=args.force)
        except Exception as exc:  # noqa: BLE001 - report and go on with the other peers
            print(f"{p}: FAILED: {exc}")
            failed.append(p)
    if failed:
        print(f"failed: {', '.join(failed)} (logs in {VENVS})")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())

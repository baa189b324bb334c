"""A quiet start: no warp notices, no GL probing; real messages still pass."""
import os
import subprocess
import sys

from cibc_jax import _startup


def test_only_the_absent_warp_notices_are_dropped():
    text = ("Failed to import warp: No module named 'warp'\n"
            "Failed to import mujoco_warp: No module named 'warp'\n"
            "Failed to import warp: CUDA driver version is insufficient\n"
            "something else\n")
    assert _startup.filter_warp_notice(text) == ("Failed to import warp: CUDA driver version is insufficient\n"
                                                 "something else\n")


def test_importing_the_package_prints_nothing():
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "DISPLAY")}
    proc = subprocess.run([sys.executable, "-c", "import cibc_jax.envs, cibc_jax.train; import dm_control.suite"],
                          capture_output=True, text=True, env=env, cwd=os.path.dirname(os.path.dirname(__file__)))
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert proc.stdout == "" and proc.stderr == "", (proc.stdout, proc.stderr)


def test_make_setup_keeps_setuptools_editable_install_warning_off_the_terminal():
    """setuptools prints a block for every editable install (a BuildBackendWarning, a UserWarning);
    `make setup` installs with that warning ignored (checked by hand: no block is printed)."""
    root = os.path.join(os.path.dirname(__file__), "..")
    proc = subprocess.run(["make", "-n", "setup", "VENV=/nonexistent/venv"], cwd=root, capture_output=True, text=True)
    (install,) = [line for line in proc.stdout.splitlines() if "pip install" in line and "-e" in line]
    assert install.startswith("PYTHONWARNINGS=ignore::UserWarning ")

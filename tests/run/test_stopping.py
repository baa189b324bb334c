"""stopping.wait's poll hook, the note the first slow iteration of updates says through it, the bar's clock."""
import pytest

from cibc_jax.run import stopping, timeleft


class _Pending:
    """An array stand-in that is computed after `polls` readiness checks."""

    def __init__(self, polls: int):
        self.left = polls

    def is_ready(self) -> bool:
        self.left -= 1
        return self.left < 0


def test_wait_calls_its_hook_at_each_poll_with_the_seconds_waited():
    seen = []
    tree = {"a": _Pending(3), "b": 1.0}
    assert stopping.wait(tree, poll_seconds=0.01, on_poll=seen.append) is tree
    assert len(seen) == 3 and seen == sorted(seen) and seen[0] >= 0.01
    assert stopping.wait({"a": _Pending(0)}, poll_seconds=0.01, on_poll=seen.append) and len(seen) == 3  # ready: no poll


def test_the_first_update_note_is_a_lower_bound_by_hand():
    # 45 s into the first of 249,001 iterations: at least 45 x 249,001 s = 3,112.5 hours.
    note = timeleft.first_update_note(45.0, 249_001, 500_000, accelerator=False)
    assert "still running after 45 s" in note and "at least 3112.5 hours more to 500000 frames" in note
    assert timeleft.CPU_SIZED_FLAGS in note
    # Under CPU_HOURS_WARNING hours (or on an accelerator) no CPU-sized flags; minutes below an hour.
    short = timeleft.first_update_note(40.0, 30, 960, accelerator=False)
    assert "at least 20 minutes more to 960 frames" in short and timeleft.CPU_SIZED_FLAGS not in short
    assert timeleft.CPU_SIZED_FLAGS not in timeleft.first_update_note(45.0, 249_001, 500_000, accelerator=True)


def test_the_time_left_counts_days_instead_of_wrapping_at_24_hours():
    assert timeleft.clock(59.6) == "00:01:00" and timeleft.clock(3 * 3600 + 62) == "03:01:02"
    assert timeleft.clock(348 * 3600 + 125) == "14d 12:02:05"  # (a plain H:M:S clock said 12:02:05)
    assert timeleft.clock(86400) == "1d 00:00:00"


def test_the_bar_shows_the_last_evaluation_with_its_frame():
    assert timeleft.eval_label(489.4, 20_000) == "489 @ 20k"
    assert timeleft.eval_label(227.0, 1_500_000) == "227 @ 1.5M" and timeleft.eval_label(3.0, 512) == "3 @ 512"

    class Bar:
        def set_postfix(self, post):
            self.post = post

        def update(self, n):
            pass
    bar = timeleft.Bar.__new__(timeleft.Bar)
    bar.bar = Bar()
    bar.update(16, 50.0, (489.4, 20_000), "train", 60.0)
    assert bar.bar.post["eval"] == "489 @ 20k"


@pytest.mark.slow
@pytest.mark.parametrize("sig,phase", [("SIGTERM", "compiling the training program"),
                                       ("SIGINT", "building the agents")])
def test_a_signal_before_the_first_chunk_stops_within_5_seconds_in_one_line(sig, phase, tmp_path):
    """The build or the compile is left to its thread: the run stops at once, says one stop line,
    exit 128 + N; a second signal right after that line changes nothing (no traceback, same code)."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from tiny import TINY_FLAGS
    out = str(tmp_path / "run")
    env = dict(os.environ, PYTHONUNBUFFERED="1", JAX_COMPILATION_CACHE_DIR=str(tmp_path / "cache"))  # no cache hit
    proc = subprocess.Popen([sys.executable, "-m", "cibc_jax.train", *TINY_FLAGS, "--out", out, "--no-progress",
                             "--no-tensorboard", "--ignore-disk-space"], stderr=subprocess.PIPE, text=True, env=env)
    lines = []
    for line in proc.stderr:
        lines.append(line)
        if line.startswith(phase):
            break
    # The phase's line is said once its stop handling is in place: a signal right after it lands in the
    # build or the compile (seconds to tens of seconds on a CPU), with no sleep to wait for a state.
    sent = time.perf_counter()
    proc.send_signal(getattr(signal, sig))
    first = proc.stderr.readline()
    assert time.perf_counter() - sent < 5.0
    try:
        proc.send_signal(getattr(signal, sig))   # the impatient second press
    except ProcessLookupError:   # already gone
        pass
    rest = first + proc.stderr.read()
    code = proc.wait(timeout=60)
    assert code == 128 + getattr(signal, sig), rest
    stops = [line for line in rest.splitlines() if line.strip()]
    assert len(stops) == 1 and stops[0].startswith(f"stopped by {sig} before the first chunk"), rest

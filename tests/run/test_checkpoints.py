"""checkpoints: damaged checkpoints of real runs cost one warning line and resume from the one before."""
import json
import os
import subprocess
import sys

import pytest

from cibc_jax.run import checkpoints
from paths import TESTS

HERE = TESTS


def test_reason_is_the_innermost_message_on_one_short_line():
    try:
        try:
            raise ValueError('OUT_OF_RANGE: Error reading "buffers.reward/0.0.0" in OCDBT database at local file '
                             '"/somewhere/iter_000000500/": Requested byte range [1620265, 1623949) is not valid '
                             'for value of size 100')
        except ValueError as inner:
            raise Exception("Encountered error while reading array index: (slice(0, 1, 1),). See full TensorStore "
                            "details: <bound method spec of TensorStore({\n 'base': {...}\n})>") from inner
    except Exception as err:
        line = checkpoints.reason(err)
    assert line == ('OUT_OF_RANGE: Error reading "buffers.reward/0.0.0": Requested byte range [1620265, 1623949) '
                    'is not valid for value of size 100')
    assert len(checkpoints.reason(ValueError("x" * 500))) == checkpoints.REASON_CHARS
    assert "\n" not in checkpoints.reason(ValueError("two\nlines"))


@pytest.mark.slow
def test_every_kind_of_damage_resumes_from_the_older_checkpoint_with_one_warning(tmp_path):
    """The matrix of issue 25 on a real run's checkpoints (tests/corrupt_resume.py), after a fresh run
    and after one extended 800 -> 1600 frames (more evaluation cohorts: its evaluations overlap)."""
    proc = subprocess.run([sys.executable, os.path.join(HERE, "corrupt_resume.py"), str(tmp_path)],
                          capture_output=True, text=True, timeout=1500)
    out, err = proc.stdout, proc.stderr
    assert proc.returncode == 0, err[-3000:]
    for text in (out, err):
        assert "Traceback" not in text and "Exception ignored" not in text, text[-3000:]
    records = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    # The extension kept the rows so far, evaluated on the same grid to the new end (50 -> 100
    # iterations of 16 frames, every 25), and its config and newest checkpoint say 1600 frames.
    # Every checkpoint of the extension is written with config.json already saying 1600 frames.
    extension = records[0]
    assert extension == {"extension": "800->1600", "complete": True, "frames": 1600, "rows_kept": True,
                         "eval_frames": [0, 400, 800, 1200, 1600], "config_frames": 1600, "config_at_saves": [1600],
                         "last_checkpoint": 100}
    # Killed between the extension's config and its checkpoint: evaluate reads the shorter run's newest
    # agents (iteration 50), and a resume extends again to exactly the uninterrupted extension's rows.
    assert records[1] == {"killed_extension": True, "evaluate_reads": 50, "complete": True, "rows_equal": True}
    cases = [r for r in records if "resumed_at" in r]
    assert len(cases) == 2 * 8
    for case in cases:
        assert case["complete"] and case["rows_equal"], case
        assert case["warnings"] == 1 and case["resumed_at"] == [case["older_frames"]], case
    # Each case's warning is one line naming the checkpoint, the damaged file and why, briefly.
    blocks = err.split("== CASE ")[1:]
    for block in blocks[:-1]:
        [warning] = [line for line in block.splitlines() if line.startswith("warning:")]
        assert "iter_" in warning and "unreadable (" in warning and "using iter_" in warning
        assert len(warning.split("unreadable (", 1)[1].split("); using", 1)[0]) <= checkpoints.REASON_CHARS + 40
    assert "has 0 bytes of" in blocks[0] and "is missing" in blocks[3] and "CRC-32" in blocks[4]
    # With no checkpoint intact, the CLI exits 2 with one error line.
    assert records[-1] == {"case": "none intact", "exit": 2}
    last = [line for line in blocks[-1].splitlines() if line.strip()]
    errors = [line for line in last if line.startswith("error:")]
    assert len(errors) == 1 and "no intact checkpoint" in errors[0]
    assert not any(line.startswith("warning:") for line in last)

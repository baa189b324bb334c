"""Where things are, for tests in any folder of tests/ (helpers such as tiny.py sit here, at its top)."""
import os

TESTS = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(TESTS)
EXPERIMENTS = os.path.join(REPO, "experiments")

"""What the commands (`train`, `evaluate`, `probe`) share: a parser whose errors are one line, and the
interpreter as a command to print. A command imports this, never another command."""
from __future__ import annotations

import argparse
import os
import sys


class OneLineParser(argparse.ArgumentParser):
    """Bad flags give one `error:` line and a pointer to --help (not argparse's usage block)."""

    def error(self, message):
        self.exit(2, f"error: {message} (see {self.prog} --help)\n")


def python_command() -> str:
    """This interpreter as a command to print (the venv's python, relative where it is below here)."""
    relative = os.path.relpath(sys.executable)
    return relative if not relative.startswith("..") else sys.executable

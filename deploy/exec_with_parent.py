"""Run a command that dies with the launcher: ``python -m deploy.exec_with_parent PID CMD...``.

The launcher starts every child through this: it asks the kernel to SIGTERM it when the
launcher (PID) dies (Linux ``PR_SET_PDEATHSIG``, kept across exec), then execs CMD in its
place, same process. This replaces a ``preexec_fn``: Python code run between fork and exec in
a threaded parent (the launcher has Zenoh and supervision threads) can deadlock on a lock held
by another thread, leaving a child that never execs — a service that never comes back.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys

PR_SET_PDEATHSIG = 1


def main(argv: list[str]) -> int:
    if len(argv) < 2 or not argv[0].isdigit():
        print("usage: python -m deploy.exec_with_parent PARENT_PID COMMAND [ARGS...]", file=sys.stderr)
        return 2
    parent, command = int(argv[0]), argv[1:]
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        pass  # not Linux: Python services still watch their parent (shared/service.py)
    if os.getppid() != parent:
        return 1  # the launcher died before we could ask: do not start an orphan
    os.execvp(command[0], command)
    return 127  # not reached


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

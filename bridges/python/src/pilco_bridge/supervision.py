"""Following a supervisor: a plant started by ``lab`` stops when ``lab`` dies.

``lab`` sets ``PILCO_PARENT_PID`` to its pid in every child's environment
(the Rust nodes read it in ``bus::cli::parent_gone``; this is the same rule
for Python plants). With it set, the plant asks the kernel for a SIGTERM
when its parent dies (Linux ``prctl(PR_SET_PDEATHSIG)``), so whatever kills
``lab`` (SIGKILL included) the plant stops the way a SIGTERM stops it:
cleanly, its session closed. The request only covers a parent that is
still alive, so the parent's pid is checked afterwards (the race the
request leaves open).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from typing import Mapping, Optional

PARENT_PID_ENV = "PILCO_PARENT_PID"
"""Environment variable a supervisor sets to its pid."""

_PR_SET_PDEATHSIG = 1


def parent_gone(environ: Optional[Mapping[str, str]] = None) -> bool:
    """Whether the supervisor named by ``PILCO_PARENT_PID`` is gone.

    With the variable set, arranges a SIGTERM for this process when its
    parent dies (Linux), then checks the parent is still the one named.
    Install the SIGTERM handler first. Without the variable: ``False``,
    nothing arranged. Raises ``ValueError`` for a value that is no pid and
    ``OSError`` if the kernel refuses the request.
    """
    env = os.environ if environ is None else environ
    value = env.get(PARENT_PID_ENV)
    if value is None:
        return False
    try:
        parent = int(value.strip())
    except ValueError:
        raise ValueError(f"{PARENT_PID_ENV}={value!r} is not a process id") from None
    if parent <= 0:
        raise ValueError(f"{PARENT_PID_ENV}={value!r} is not a process id")
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"asking for a SIGTERM when the parent dies: {os.strerror(err)}")
    return os.getppid() != parent

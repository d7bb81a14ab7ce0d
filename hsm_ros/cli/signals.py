"""Ctrl-C and SIGTERM for every tool: one handler from the first line of ``main()``, a quiet exit.

Python raises KeyboardInterrupt on SIGINT only where SIGINT was not ignored when it started: a
background job of a non-interactive shell (``tool &`` in a script) inherits it ignored, and a
``kill -INT`` of it would be lost. SIGTERM, which a launch system sends after SIGINT, ends a
Python process on the spot, without clean-up. :func:`tool_main` handles both from the first line
of a tool's ``main()``, before its heavy imports (torch, rclpy), so that an interrupt at any
moment of start-up ends the tool quietly, never with a traceback. It also turns a tool's import of
what the torch extra installs, where it is not installed (an installation of the runtime extra
alone), into one line naming the extra.
"""

from __future__ import annotations

import functools
import signal
import sys
from collections.abc import Callable
from pathlib import Path
from types import FrameType

#: The signals every tool stops on.
STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
#: The top-level modules that come with setup.py's torch extra (torch and the tools around it).
TORCH_EXTRA_MODULES = ("torch", "skimage", "scipy", "trimesh", "embreex", "matplotlib")

Main = Callable[..., int]


class Stopped(KeyboardInterrupt):
    """SIGINT or SIGTERM arrived: a KeyboardInterrupt, which a tool may handle as it does Ctrl-C."""

    def __init__(self, number: int) -> None:
        super().__init__(signal.Signals(number).name)
        self.number = number


def _stop(number: int, frame: FrameType | None) -> None:
    raise Stopped(number)


def tool_main(*, interrupted_exit: int | None = None) -> Callable[[Main], Main]:
    """Decorates a console script's ``main(argv=None)``.

    Called with the process's own command line (no argument, as a console script calls it),
    ``main`` owns the process's signals: from its first line on, SIGINT and SIGTERM raise
    :class:`Stopped` in the main thread, also where SIGINT was inherited ignored. A Stopped that
    ``main`` does not handle itself ends the tool quietly with exit status ``interrupted_exit``
    (0 for a tool that Ctrl-C normally ends) or, by default, 128 + the signal's number (130 for
    SIGINT, 143 for SIGTERM), the status a shell gives an interrupted job. On the way out both
    signals are ignored: the process is ending, and a second Ctrl-C must not raise in the
    interpreter's clean-up. A ModuleNotFoundError for a module of the torch extra
    (:data:`TORCH_EXTRA_MODULES`) ends it with one line naming the extra (exit status 1). Called with an argument list (from Python), signals and errors stay
    the caller's.
    """

    def decorate(main: Main) -> Main:
        @functools.wraps(main)
        def run(argv: list[str] | None = None) -> int:
            if argv is not None:
                return main(argv)
            for number in STOP_SIGNALS:
                signal.signal(number, _stop)
            try:
                return main()
            except Stopped as stopped:
                return 128 + stopped.number if interrupted_exit is None else interrupted_exit
            except ModuleNotFoundError as error:
                if (error.name or "").partition(".")[0] not in TORCH_EXTRA_MODULES:
                    raise
                print(f"{Path(sys.argv[0]).name}: error: this needs the torch extra, and {error.name} is not installed "
                      "here: pip install 'hsm_ros[torch]' (without it, hsm_node and hsm_disparity run exported "
                      "stages: backend onnxruntime, openvino or auto)", file=sys.stderr)
                return 1
            finally:
                for number in STOP_SIGNALS:
                    signal.signal(number, signal.SIG_IGN)

        return run

    return decorate

"""The rules every command and experiment runs under (one-line errors, exit statuses, signals,
a closed pipe), importable without the numeric code."""

from __future__ import annotations

import os
import signal
import sys
import threading

from p2a_jax.cli.parser import EXIT_USAGE
from p2a_jax.errors import P2AError


class Terminated(BaseException):
    """SIGTERM, raised in the main thread like KeyboardInterrupt, so every open run folder is
    cleaned up on the way out."""


def _raise_terminated(signum, frame):
    raise Terminated


def guarded(name: str, fn) -> int:
    """Call `fn()` under the rules every command and experiment follows: an error the user caused
    (P2AError) prints one line on stderr and gives exit status 2; Ctrl-C gives 130 and SIGTERM 143,
    each after the open run folders were cleaned up (the exception unwinds through them); a closed
    output pipe ends the command quietly with 141. An int returned by `fn` is the exit status;
    anything else counts as 0."""
    in_main_thread = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, _raise_terminated) if in_main_thread else None
    try:
        code = fn()
        return code if isinstance(code, int) and not isinstance(code, bool) else 0
    except P2AError as e:
        print(f"{name}: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print(f"{name}: interrupted", file=sys.stderr)
        return 130
    except Terminated:
        print(f"{name}: terminated", file=sys.stderr)
        return 143
    except BrokenPipeError:
        # The reader went away (`p2a check-map m.txt | head`): stop quietly, as Unix tools do,
        # and keep Python from reporting the same error again when it flushes stdout at exit.
        try:
            devnull = os.open(os.devnull, os.O_WRONLY)
            os.dup2(devnull, sys.stdout.fileno())
            os.close(devnull)
        except (OSError, ValueError):  # stdout is not a file (captured, replaced)
            pass
        return 141
    finally:
        if in_main_thread:
            signal.signal(signal.SIGTERM, previous)

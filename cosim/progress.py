"""Progress of the long commands, phase by phase, on stderr.

``cosim train`` and ``cosim export onnx`` run phases of many seconds (data generation, tree
conversion, parity checks) where a progress bar has nothing to count; :class:`PhaseLog` prints
one line when a phase starts and its duration when it ends, so the command is never silent for
long.  Loops with a count show a tqdm bar (:func:`progress_bar`).
"""

from __future__ import annotations

import sys
import time

__all__ = [
    "NON_TERMINAL_INTERVAL_S", "LineStream", "PhaseLog", "progress_bar",
]

#: Seconds between two drawings of a bar on a stderr that is not a terminal (a CI log, a
#: file): each drawing is a line there, not an update in place.
NON_TERMINAL_INTERVAL_S = 5.0


def progress_bar(iterable=None, **options):
    """A tqdm bar on stderr (``options`` as tqdm's).  When stderr is not a terminal it is drawn
    at most every :data:`NON_TERMINAL_INTERVAL_S` and in plain characters, so that a log gets a
    line now and then, not ten frames a second of block characters."""
    from tqdm import tqdm

    stream = options.setdefault("file", sys.stderr)
    if not getattr(stream, "isatty", lambda: False)():
        options["mininterval"] = max(options.get("mininterval", 0.1), NON_TERMINAL_INTERVAL_S)
        options["ascii"] = True
        options["file"] = LineStream(stream)
    return tqdm(iterable, **options)


class LineStream:
    """A text stream that ends a line where tqdm would return the cursor to redraw in place:
    on a log each drawing of a bar is then a line of its own (with the carriage returns kept,
    a file shows one line that a pager prints as ``^M``-joined frames).  The spaces with which
    tqdm erases a longer drawing are left out, and so is the drawing of spaces alone with which
    a bar that is not left (``leave=False``) clears itself: on a log, a blank line."""

    def __init__(self, stream) -> None:
        self._stream = stream
        self._at_line_start = True

    def write(self, text: str) -> int:
        out = []
        for i, part in enumerate(text.split("\r")):
            if i > 0 and not self._at_line_start:  # a carriage return ends a drawn line
                out.append("\n")
                self._at_line_start = True
            if not part.endswith("\n"):  # the spaces that erase a longer drawing in place:
                part = part.rstrip(" ")    # on a log there is nothing to erase
            if part:
                out.append(part)
                self._at_line_start = part.endswith("\n")
        self._stream.write("".join(out))
        return len(text)

    def flush(self) -> None:
        self._stream.flush()


class PhaseLog:
    """Announce phases: ``start(name)`` ends the current phase (printing its duration) and
    begins the next; :meth:`done` ends the last one.

    Parameters
    ----------
    command : str
        The prefix of every line (``"cosim train"``).
    enabled : bool
        False: print nothing (tests, library use).
    stream : file, optional
        Default ``sys.stderr``.
    """

    def __init__(self, command: str, enabled: bool = True, stream=None) -> None:
        self.command = command
        self.enabled = enabled
        self.stream = stream
        self._name: str | None = None
        self._started_s = 0.0

    def _print(self, text: str) -> None:
        if self.enabled:
            print(f"{self.command}: {text}", file=self.stream or sys.stderr, flush=True)

    def start(self, name: str) -> None:
        self.done()
        self._name, self._started_s = name, time.perf_counter()
        self._print(f"{name} ...")

    def done(self) -> None:
        if self._name is not None:
            self._print(f"{self._name} done ({time.perf_counter() - self._started_s:.1f} s)")
            self._name = None

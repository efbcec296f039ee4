"""A foreign plant FMU run in a child process, behind a step watchdog.

A plant FMU that the toolchain did not build (``plant.fmu_path`` in a scenario) is native code of
unknown quality: it may crash (SIGSEGV), hang, or ignore signals.  :class:`IsolatedFmuPlant` runs
it in a child process of its own (``python -m cosim.fmu.isolated``), talking over a socket pair:
one round trip a step.  Then

- a crash ends the child, not the run's process: the run stops with one message naming the FMU,
  the signal and the simulated time; during a step (:class:`ForeignFmuStepError`) the run's
  results up to there are kept, marked incomplete (exit 1), as for a step the FMU refuses; at
  the start (:class:`ForeignFmuError`: also an FMU that will not instantiate or initialize) the
  run has not begun (exit 2);
- a call that does not answer within :data:`STEP_TIMEOUT_S` (instantiation:
  :data:`START_TIMEOUT_S`) is a hang: the child is killed and the run stops the same way;
- Ctrl-C and SIGTERM reach the parent, which kills the child on its way out; a parent killed by
  SIGKILL takes the child with it (Linux ``PR_SET_PDEATHSIG``).

The child gates and extracts the FMU exactly as :class:`cosim.fmu.plant.FmuPlant` does (it *is*
an ``FmuPlant``), and the values it returns are the same floats, so an isolated run gives the
same results as an in-process one.
"""

from __future__ import annotations

import os
import pickle
import signal
import struct
import subprocess
import sys
from multiprocessing.connection import Connection, Pipe
from pathlib import Path

from cosim.errors import UserError
from cosim.paths import PROJECT_ROOT
from cosim.plant.interface import PlantConfig, PlantSample

__all__ = ["ForeignFmuError", "ForeignFmuStepError", "IsolatedFmuPlant", "START_TIMEOUT_S",
           "STEP_TIMEOUT_S"]

#: Seconds a foreign FMU may take to answer one doStep (with its reads).
STEP_TIMEOUT_S = 10.0
#: Seconds the child may take to start, gate, extract and instantiate the FMU.
START_TIMEOUT_S = 120.0


_STEP = struct.Struct("=dd")  # v_volt, dt_s
_VALUES = struct.Struct("=ddq")  # y_um, y_true_um, active_index
_OK, _FAILED = b"\x00", b"\x01"


class ForeignFmuError(UserError):
    """A foreign plant FMU would not start, crashed or hung; the message names it (and the
    signal and the time)."""


class ForeignFmuStepError(ForeignFmuError, ValueError):
    """A foreign plant FMU crashed or hung during a step: to the master a step the plant could
    not make (a ``ValueError``, as a refused step), so the run ends incomplete with what it
    computed up to there kept and the message in its results."""


class IsolatedFmuPlant:
    """:class:`cosim.fmu.plant.FmuPlant` of a foreign FMU, in a child process.

    Parameters
    ----------
    config : PlantConfig
        As for ``FmuPlant``.
    fmu_path : Path
        The foreign FMU.
    binding : FmuBinding, optional
        As for ``FmuPlant``: the FMU run as a plain plant of one input and one output.
    step_timeout_s, start_timeout_s : float
        The watchdog's limits, s.
    """

    def __init__(self, config: PlantConfig, fmu_path: Path | str, binding=None,
                 step_timeout_s: float = STEP_TIMEOUT_S, start_timeout_s: float = START_TIMEOUT_S):
        self.fmu_path = Path(fmu_path).resolve()
        self.step_timeout_s = float(step_timeout_s)
        self._t_s = 0.0
        self._binding = binding
        self._process = None
        self._conn = None
        parent_end, child_end = Pipe(duplex=True)
        env = dict(os.environ)
        env["PYTHONPATH"] = os.pathsep.join(
            [str(PROJECT_ROOT)] + ([env["PYTHONPATH"]] if env.get("PYTHONPATH") else []))
        try:
            self._process = subprocess.Popen(
                [sys.executable, "-m", "cosim.fmu.isolated", str(child_end.fileno()),
                 str(os.getpid())],
                pass_fds=[child_end.fileno()], env=env, stdin=subprocess.DEVNULL)
        finally:
            child_end.close()
        self._conn = parent_end
        try:
            self._conn.send(("start", config, str(self.fmu_path), binding))
            self._values = self._answer("start", start_timeout_s)
        except BaseException:
            self.close()
            raise

    # -- the Plant interface ----------------------------------------------------------------
    @property
    def time_s(self) -> float:
        """Current time, s."""
        return self._t_s

    def read(self) -> PlantSample:
        y_um, y_true_um, index = self._values
        return PlantSample(y_um=y_um, y_true_um=y_true_um, active_index=index)

    def read_values(self) -> tuple[float, float, int]:
        """``(y_um, y_true_um, active_index)`` after the last step."""
        return self._values

    def step(self, v_volt: float, dt_s: float) -> None:
        """One doStep of ``dt_s`` s with input ``v_volt`` V, in the child (watched)."""
        if self._conn is None:
            raise ValueError("IsolatedFmuPlant.step() after close()")
        conn = self._conn
        try:
            conn.send_bytes(_STEP.pack(float(v_volt), float(dt_s)))
        except OSError:
            self._crashed("step")
        if not conn.poll(self.step_timeout_s):
            self._hung("step", self.step_timeout_s)
        try:
            reply = conn.recv_bytes()
        except (EOFError, OSError):
            self._crashed("step")
        if reply[:1] != _OK:
            self._raise_reply(*pickle.loads(reply[1:]))
        self._values = _VALUES.unpack(reply[1:])
        self._t_s += dt_s

    def close(self) -> None:
        """End the child (politely, then by SIGKILL) and release the pipe."""
        conn, self._conn = self._conn, None
        process, self._process = self._process, None
        if conn is not None:
            try:
                conn.send_bytes(b"close")
            except (OSError, ValueError):
                pass
        if process is not None:
            try:
                process.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                process.kill()
                process.wait()
        if conn is not None:
            conn.close()

    def __enter__(self) -> "IsolatedFmuPlant":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def __del__(self):  # a forgotten plant must not leave its child behind
        process = getattr(self, "_process", None)
        if process is not None and process.poll() is None:
            process.kill()

    # -- internals --------------------------------------------------------------------------
    def _answer(self, call: str, timeout_s: float):
        """The child's answer to ``call``, or the error that ends the run."""
        conn = self._conn
        if not conn.poll(timeout_s):
            self._hung(call, timeout_s)
        try:
            kind, payload = conn.recv()
        except (EOFError, OSError):
            self._crashed(call)
        if call == "start" and kind == "refused":  # the FMU's own refusal to start, not ours
            raise ForeignFmuError(f"{self.fmu_path}: the plant FMU did not start"
                                  f"{self._parameters_note()}: {payload}")
        return self._raise_reply(kind, payload)

    def _parameters_note(self) -> str:
        """The start values the scenario set on the FMU, which its refusal may be about."""
        parameters = getattr(self._binding, "parameters", ())
        if not parameters:
            return ""
        shown = ", ".join(f"{name} = {value!r}" for name, value in parameters)
        return f" with plant.fmu_parameters {shown}"

    def _error_class(self, call: str):
        return ForeignFmuStepError if call == "step" else ForeignFmuError

    def _hung(self, call: str, timeout_s: float):
        self._kill()
        raise self._error_class(call)(
            f"{self.fmu_path}: the foreign plant FMU did not answer {call} within "
            f"{timeout_s:g} s at t = {self._t_s:g} s (it hangs); it was stopped")

    def _crashed(self, call: str):
        code = self._kill()
        how = _signal_text(-code) if code and code < 0 else f"exit status {code}"
        raise self._error_class(call)(
            f"{self.fmu_path}: the foreign plant FMU crashed during {call} at t = "
            f"{self._t_s:g} s ({how}); the run was stopped") from None

    @staticmethod
    def _raise_reply(kind: str, payload):
        if kind == "ok":
            return payload
        if kind == "user-error":
            raise UserError(payload)
        if kind == "refused":  # a call the FMU refused (FmuPlant's ValueError)
            raise ValueError(payload)
        raise RuntimeError(f"the foreign plant FMU's process failed: {payload}")

    def _kill(self) -> int | None:
        process = self._process
        if process is None:
            return None
        if process.poll() is None:
            process.kill()
        code = process.wait()
        self.close()
        return code


# ------------------------------------------------------------------------------------------------
# the child


def _die_with_parent(parent_pid: int) -> None:
    import ctypes
    import ctypes.util

    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        libc.prctl(1, signal.SIGKILL, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent_pid:
        os._exit(1)


def _error_reply(exc: BaseException) -> tuple[str, str]:
    """``(kind, message)``: "user-error" (the gate's refusals), "refused" (a call the FMU
    refused: :class:`~cosim.fmu.plant.FmuPlant` raises ValueError for those) or "error" (a
    fault of this process, not the FMU's, kept apart so that it is not taken for one)."""
    if isinstance(exc, UserError):
        return "user-error", str(exc)
    if isinstance(exc, ValueError):
        return "refused", str(exc)
    return "error", f"{type(exc).__name__}: {exc}"


def _serve(conn: Connection) -> None:
    """The child: start the FmuPlant, then answer steps until told to close.

    A step's reply is ``_OK`` and the packed values, or ``_FAILED`` and the pickled
    ``(kind, message)`` of the exception the FMU raised.
    """
    from cosim.fmu.plant import FmuPlant

    try:
        _, config, fmu_path, binding = conn.recv()
        plant = FmuPlant(config, fmu_path=fmu_path, binding=binding)
    except EOFError:
        return
    except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises
        conn.send(_error_reply(exc))
        return
    try:
        conn.send(("ok", plant.read_values()))
        while True:  # the hot loop: packed doubles each way, one round trip a step
            try:
                message = conn.recv_bytes()
            except EOFError:
                return
            if len(message) != _STEP.size:
                return  # "close"
            try:
                plant.step(*_STEP.unpack(message))
                conn.send_bytes(_OK + _VALUES.pack(*plant.read_values()))
            except Exception as exc:  # noqa: BLE001 - reported to the parent, which raises
                conn.send_bytes(_FAILED + pickle.dumps(_error_reply(exc)))
    finally:
        plant.close()


def main(argv: list[str]) -> int:
    fd, parent_pid = int(argv[0]), int(argv[1])
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides; it kills us if need be
    _die_with_parent(parent_pid)
    _serve(Connection(fd))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))


def _signal_text(number: int) -> str:
    """``signal 11 (SIGSEGV)``, or ``signal 40`` for a number without a name (real-time ones)."""
    try:
        return f"signal {number} ({signal.Signals(number).name})"
    except ValueError:
        return f"signal {number}"

"""Progress on stderr from the first second: a ticking "compiling ..." line.

JAX compiles a sweep's chunk or a tuning step's gradient before the first
result, for seconds to minutes; ``Ticker`` shows that time passing. It stays
silent for its first ``delay_s`` (a cached executable, or an input error
raised at once, prints nothing), then on a terminal rewrites its line every
``poll_s``; in a log (not a terminal) it prints a start line, a line every
``LOG_INTERVAL_S`` and the final time.
"""

import sys
import threading
import time
from typing import Callable, Optional

LOG_INTERVAL_S = 15.0
_active = set()  # running tickers, for stop_all


def _clock(seconds: float) -> str:
  return f"{seconds:.0f} s" if seconds < 60 else f"{int(seconds // 60)} min {seconds % 60:02.0f} s"


class Ticker:
  """``message ... 12 s`` on ``stream``, ticking until ``stop`` (or ``until()`` is true).

  Args:
    message: what is happening, e.g. "compiling the first chunk".
    stream: where to write (stderr).
    enabled: False: write nothing.
    until: polled every ``poll_s``; once it is true (e.g. a progress bar
      opened), the ticker stops itself.
    poll_s: polling and refresh period [s].
    delay_s: nothing is written before this much time has passed.
  """

  def __init__(self, message: str, stream=None, enabled: bool = True,
               until: Optional[Callable[[], bool]] = None, poll_s: float = 0.25,
               delay_s: float = 1.0):
    self.message = message
    self.stream = stream or sys.stderr
    self.enabled = enabled
    self.until = until
    self.poll_s = poll_s
    self.delay_s = delay_s
    self.start = time.perf_counter()
    self.elapsed: Optional[float] = None
    self._shown = False
    self._done = threading.Event()
    self._lock = threading.Lock()
    self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
    self._thread = threading.Thread(target=self._tick, daemon=True)

  def __enter__(self) -> "Ticker":
    return self.begin()

  def __exit__(self, exc_type, *exc) -> None:
    self.stop(quiet=exc_type is not None)  # an error message owns the last line

  def begin(self) -> "Ticker":
    """Starts the clock (and the thread that writes); returns the ticker."""
    self.start = time.perf_counter()
    if self.enabled:
      _active.add(self)
      self._thread.start()
    return self

  def _write(self, text: str, end: str = "\n") -> None:
    prefix = "\r\033[K" if self._tty else ""
    self.stream.write(prefix + text + end)
    self.stream.flush()

  def _tick(self) -> None:
    last_log = self.start
    while not self._done.wait(self.poll_s):
      now = time.perf_counter()
      if self.until is not None and self.until():
        shown = self._shown
        self.stop()
        if shown:
          redraw_tqdm_bars()  # the line just written replaced the bar's first frame
        return
      with self._lock:
        if self._done.is_set() or now - self.start < self.delay_s:
          continue
        if not self._shown:
          self._shown = True
          self._write(f"{self.message} ...", end="" if self._tty else "\n")
        elif self._tty:
          self._write(f"{self.message} ... {_clock(now - self.start)}", end="")
        elif now - last_log >= LOG_INTERVAL_S:
          last_log = now
          self._write(f"{self.message} ... {_clock(now - self.start)}")

  def stop(self, quiet: bool = False) -> float:
    """Stops ticking; writes ``message: N s`` if it wrote anything and not ``quiet``.

    Returns the elapsed time [s].
    """
    with self._lock:
      if self._done.is_set():
        return self.elapsed
      self._done.set()
      self.elapsed = time.perf_counter() - self.start
      _active.discard(self)
      if self._shown and not quiet:
        self._write(f"{self.message}: {_clock(self.elapsed)}")
      elif self._shown and self._tty:
        self._write("", end="")  # clears the line
    return self.elapsed


def stop_all(quiet: bool = True) -> None:
  """Stops every running ticker (``asmc`` does before it prints an error)."""
  for ticker in list(_active):
    ticker.stop(quiet=quiet)


def tqdm_bar_open() -> bool:
  """Whether a tqdm progress bar exists in this process (a sweep's, once compiled)."""
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel

  return any(not getattr(bar, "disable", False) for bar in list(getattr(tqdm, "_instances", ())))


def redraw_tqdm_bars() -> None:
  from tqdm import tqdm  # pylint: disable=import-outside-toplevel

  for bar in list(getattr(tqdm, "_instances", ())):
    if not getattr(bar, "disable", False):
      bar.refresh()

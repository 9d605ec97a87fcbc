"""An independent checker of grid certificates (``coils-check``): a few hundred lines with an
interval arithmetic of its own (:mod:`checker._arith`), importing nothing of :mod:`verify`."""
from checker._replay import Replay as Replay, Rejected as Rejected, replay as replay

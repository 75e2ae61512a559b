"""How chunks are executed: the one options object that `run --sim`, `run --robot`, `eval` and the studies pass whole to
the chunk executor, and that every episode summary records whole (``"chunk_execution"``).

One name per concept. The **delay** d is the inference delay in control ticks: the next chunk is computed from an
observation d ticks before the switch, and joined d actions in (the RTC papers' d; the CLI's ``--delay``). See
kinrt_edge/runtime/executor.py for the timing. Adding an option: a field here (its default and range), its flag in
kinrt_edge/cli_support.py (``CHUNK_FLAGS``), and its tests; nothing else reads the fields one by one.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import asdict, dataclass, fields
from typing import Any

from kinrt_edge.core.errors import ConfigError

MINIMUM = {"actions_per_chunk": 1, "delay": 0, "crossfade": 0}  # the whole-number fields' lower bounds (the CLI's min= too)


@dataclass(frozen=True)
class ChunkExecution:
    actions_per_chunk: int = 25  # actions run from each chunk before the next one takes over (S)
    delay: int = 2  # inference delay d in ticks (sim: imposed exactly; real time: the start of the measured estimate)
    rtc: bool | None = None  # real-time chunking: commit the d actions run during the delay (None: if the model was trained for it)
    synchronous: bool = False  # hold still at each switch until the next chunk is there, then run it from its start
    crossfade: int = 10  # blend each new chunk into the running one over this many ticks (0: at once; capped at S; never synchronous)
    adaptive_delay: bool | None = None  # re-estimate d from the measured latency after every chunk (None: in real time, unless synchronous)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name in MINIMUM:  # whole numbers (a bool is not one)
                if isinstance(value, bool) or not isinstance(value, int) or value < MINIMUM[f.name]:
                    raise ConfigError(f"chunk execution: {f.name} must be a whole number >= {MINIMUM[f.name]}, got {value!r}")
            elif not (isinstance(value, bool) or (value is None and f.default is None)):
                allowed = "true, false or null (automatic)" if f.default is None else "true or false"
                raise ConfigError(f"chunk execution: {f.name} must be {allowed}, got {value!r}")
        if self.delay >= self.actions_per_chunk:
            raise ConfigError(
                f"chunk execution: a delay of {self.delay} ticks needs more actions per chunk than that (S > d), "
                f"got actions_per_chunk={self.actions_per_chunk}; give --actions-per-chunk above {self.delay} or a smaller --delay"
            )

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], source: str = "chunk_execution") -> ChunkExecution:
        """The options an episode summary recorded (``source`` names it in errors); a missing field takes its default."""
        if not isinstance(data, Mapping):
            raise ConfigError(f"{source}: expected an object of chunk-execution options, got {type(data).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ConfigError(f"{source}: unknown chunk-execution options {unknown}; expected some of {sorted(known)}")
        try:
            return cls(**data)
        except ConfigError as err:
            raise ConfigError(f"{source}: {err}") from None

"""How long one bridge cycle takes on the virtual DIYRobot: 14 O3s over two AT adapters (pty cables, real bytes).

    python -m studies cycle_bench [--cycles 100] [--table firmware_bridge/diyrobot.toml]

Each cycle sends one MIT frame per motor and waits for every reply. The AT adapter paces its own frames
(3 ms apart), so the floor is 7 motors x 3 ms = 21 ms when the two arms' frames alternate. Figures for
BENCHMARKS.md; the control period must stay above them (20 Hz: 50 ms).
"""

from __future__ import annotations

import argparse
import dataclasses
import re
import time
from importlib import resources

import numpy as np

from firmware_bridge.bus import MotorBus
from firmware_bridge.motor_table import MotorTable
from firmware_bridge.rehearsal.robot import VirtualRobot


def measure(table: MotorTable, cycles: int) -> np.ndarray:
    robot = VirtualRobot(table, "cycle-bench").start()
    try:
        # period 1 ms: the cycles run back to back, so each one's time is its own cost
        with MotorBus(robot.table, robot.channel, interface="virtual", period_s=0.001, reply_timeout_s=0.25) as bus:
            bus.enable()
            times = []
            for _ in range(cycles):
                start = time.perf_counter()
                bus.hold()
                times.append(time.perf_counter() - start)
        return np.array(times)
    finally:
        robot.stop()


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--cycles", type=int, default=100)
    parser.add_argument("--table", default=None, help="motor table (default: the shipped diyrobot.toml)")
    args = parser.parse_args(argv)
    path = args.table or str(resources.files("firmware_bridge").joinpath("diyrobot.toml"))
    text = open(path).read()
    # The virtual motors' zeros are the table's, so no calibration is needed; back-to-back cycles need a
    # motor timeout longer than the 1 ms period this bench runs at.
    text = re.sub(r"(?m)^\[calibration\]\n(?:\w+ *=.*\n)*", "", text)
    table = dataclasses.replace(MotorTable.from_toml(text, source=path), motor_timeout_ms=1000.0)
    ms = measure(table, args.cycles) * 1e3
    channels = ", ".join(f"{c.name}: {c.interface}" for c in table.channels)
    print(f"{len(table.motors)} motors ({channels}), {args.cycles} cycles:")
    print(f"cycle p50 {np.median(ms):.1f} ms, p95 {np.percentile(ms, 95):.1f} ms, max {ms.max():.1f} ms")


if __name__ == "__main__":
    main()

"""DIYRobot simulation (MuJoCo)."""

from kinrt_edge.sim.gl import choose_backend

choose_backend()  # before mujoco is imported anywhere below

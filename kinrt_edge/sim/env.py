"""One task's simulated DIYRobot: physics at 2 ms, commands at the control rate, cameras on demand.

:class:`DIYRobotSim` is also the robot the chunk executor drives in
``kinrt-edge run --sim`` (it implements :class:`kinrt_edge.runtime.executor.Robot`):
``read_state`` -> (14,) joint positions, ``read_images`` -> the three camera
views, ``send_targets`` -> hold the 14 targets for one control period of
simulated time.

    sim = DIYRobotSim("pick_box", image_size=96)
    sim.reset(seed=3)
    while not sim.succeeded:
        sim.send_targets(targets)      # (14,), JOINT_NAMES order
"""

from __future__ import annotations

import mujoco
import numpy as np

import kinrt_edge.sim  # noqa: F401  (selects the GL backend before mujoco loads)
from kinrt_edge.core.errors import RobotMismatchError
from kinrt_edge.core.joints import CAMERA_NAMES, GRIPPER_INDICES, JOINT_NAMES
from kinrt_edge.safety.robot_model import EE_FRAMES, load_robot_model
from kinrt_edge.sim.render import CameraRenderer
from kinrt_edge.sim.scene import PHYSICS_TIMESTEP, build_model
from kinrt_edge.sim.tasks import Task, get_task

DEFAULT_CONTROL_HZ = 20.0
SETTLE_S = 0.3  # objects drop onto the table after a reset before the episode starts


class DIYRobotSim:
    def __init__(
        self,
        task: str | Task,
        *,
        control_hz: float = DEFAULT_CONTROL_HZ,
        image_size: int = 224,
        camera_names: tuple[str, ...] = CAMERA_NAMES,
    ):
        self.task = get_task(task) if isinstance(task, str) else task
        self.robot = load_robot_model()
        self.model = build_model(self.task)
        self.data = mujoco.MjData(self.model)
        self.joint_names = JOINT_NAMES
        self.camera_names = tuple(camera_names)
        unknown = [c for c in self.camera_names if mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, c) < 0]
        if unknown:  # checked here, not at the first render: a bundle for other cameras is refused before the episode
            raise RobotMismatchError(
                f"the policy reads cameras {unknown} the simulated DIYRobot does not have (it has {list(CAMERA_NAMES)})"
            )
        self.image_size = int(image_size)
        self.control_hz = float(control_hz)
        self.substeps = max(1, round(1.0 / (self.control_hz * PHYSICS_TIMESTEP)))
        self.control_dt = self.substeps * PHYSICS_TIMESTEP
        self._qpos = np.array([self.model.joint(n).qposadr[0] for n in JOINT_NAMES])
        self._mimic_qpos = np.array([self.model.joint(f"{JOINT_NAMES[i]}_mimic").qposadr[0] for i in GRIPPER_INDICES])
        self._actuator = np.array([self.model.actuator(n).id for n in JOINT_NAMES])
        self._renderer: CameraRenderer | None = None
        self.seed: int | None = None
        self.step_count = 0
        self.succeeded = False

    # -- episode -------------------------------------------------------------
    def reset(self, seed: int, start_pose: np.ndarray | None = None) -> None:
        """Robot at ``start_pose`` (14,) (default: the URDF home pose), the task's objects at poses drawn from
        ``seed``, objects settled."""
        self.seed = int(seed)
        rng = np.random.default_rng(self.seed)
        mujoco.mj_resetData(self.model, self.data)
        self.set_joint_positions(self.robot.home if start_pose is None else np.asarray(start_pose, dtype=float))
        self.task.reset(self, rng)
        mujoco.mj_forward(self.model, self.data)
        for _ in range(round(SETTLE_S / PHYSICS_TIMESTEP)):
            mujoco.mj_step(self.model, self.data)
        self.task.after_settle(self)
        self.step_count = 0
        self.succeeded = False

    def set_joint_positions(self, q: np.ndarray) -> None:
        """Teleport the robot to ``q`` (14,) and hold it there."""
        self.data.qpos[self._qpos] = q
        self.data.qpos[self._mimic_qpos] = q[list(GRIPPER_INDICES)]
        self.data.qvel[:] = 0.0
        self.data.ctrl[self._actuator] = q

    # -- the Robot interface ---------------------------------------------------
    def read_state(self) -> np.ndarray:
        return self.data.qpos[self._qpos].copy()

    def read_images(self) -> dict[str, np.ndarray]:
        if self._renderer is None:
            self._renderer = CameraRenderer(self.model, self.image_size, self.camera_names)
        return self._renderer.render(self.data)

    def send_targets(self, targets: np.ndarray) -> None:
        """Hold ``targets`` (14,) on the position servos for one control period."""
        self.data.ctrl[self._actuator] = targets
        for _ in range(self.substeps):
            mujoco.mj_step(self.model, self.data)
        self.step_count += 1
        if not self.succeeded and self.task.success(self):
            self.succeeded = True

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    # -- what tasks and experts read ------------------------------------------
    def body_pos(self, name: str) -> np.ndarray:
        return self.data.body(name).xpos.copy()

    def body_rot(self, name: str) -> np.ndarray:
        return self.data.body(name).xmat.reshape(3, 3).copy()

    def ee_pose(self, side: str) -> np.ndarray:
        """World pose (4, 4) of one gripper's ee site."""
        site = self.data.site(EE_FRAMES[("left", "right").index(side)])
        pose = np.eye(4)
        pose[:3, :3] = site.xmat.reshape(3, 3)
        pose[:3, 3] = site.xpos
        return pose

    def set_free_body(self, name: str, pos, quat=(1.0, 0.0, 0.0, 0.0)) -> None:
        """Place a free object (the body's freejoint) at ``pos`` with orientation ``quat`` (w, x, y, z)."""
        joint = self.model.body(name).jntadr[0]
        adr = self.model.jnt_qposadr[joint]
        self.data.qpos[adr : adr + 3] = pos
        self.data.qpos[adr + 3 : adr + 7] = quat

    def touching(self, body_a: str, body_b: str) -> bool:
        """Whether any geom of body_a is in contact with any geom of body_b."""
        a, b = self.model.body(body_a).id, self.model.body(body_b).id
        first = self.model.geom_bodyid[self.data.contact.geom1]  # (ncon,) body of each contact's geoms
        second = self.model.geom_bodyid[self.data.contact.geom2]
        return bool(np.any(((first == a) & (second == b)) | ((first == b) & (second == a))))

    def held_by(self, body: str, side: str) -> bool:
        """Both fingers of one gripper touch ``body``."""
        return self.touching(body, f"{side}_finger_a") and self.touching(body, f"{side}_finger_b")

    def warnings(self) -> dict[str, int]:
        """MuJoCo warnings raised so far (name -> count); empty on a healthy run."""
        return {mujoco.mjtWarning(i).name: int(w.number) for i, w in enumerate(self.data.warning) if w.number}

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

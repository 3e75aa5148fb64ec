"""Fetch manipulation tasks (gymnasium-robotics 1.4.2 on mujoco 3.3.7) seen through a close-up camera.

    env = FetchEnv("push", image_size=128)  # views=("image", "image_side"): a second camera too
    obs = env.reset(seed=10000)        # {"image": uint8 [s, s, 3], "state": float32 [13], "instruction": str}
    obs, success = env.step(action)    # action float [4]: dx, dy, dz in [-1, 1] (x 5 cm), gripper (+1 opens)

`state` layout (`STATE_FIELDS`): hand xyz (3), gripper opening (1, the two finger joints summed), object xyz (3),
object minus hand (3), goal xyz (3); the object entries are zero for Reach. A policy that sees images takes
`state[0:4]` (hand + gripper) as its proprio; the rest is for scripted experts and the state-MLP reference.

Fetch's default camera is too far away to see the block, so frames come from our own free camera looking at
the table from the side (the robot does not hide the block), with the goal marker enlarged. `VIEWS` names the
cameras a task can render: `image` (that one, the main view) and `image_side`, 60° around and lower, so that two
views fix the 3-D positions one oblique view leaves ambiguous (the goal of pick-and-place floats in the air).
Rendering uses the `MUJOCO_GL` backend (set to `egl` here unless the user chose one); a 128-px frame renders in
about 10 ms.
"""

from __future__ import annotations

import dataclasses
import os

import numpy as np

os.environ.setdefault("MUJOCO_GL", "egl")  # before mujoco is imported: headless CPU/GPU rendering

STATE_FIELDS = {
    "hand": slice(0, 3),
    "gripper": slice(3, 4),
    "object": slice(4, 7),
    "rel": slice(7, 10),
    "goal": slice(10, 13),
}
STATE_DIM = 13
ACTION_DIM = 4
CONTROL_HZ = 25.0  # Fetch steps are 0.04 s (20 substeps of 2 ms)


@dataclasses.dataclass(frozen=True)
class Task:
    name: str
    env_id: str
    instruction: str
    max_steps: int = 50  # gymnasium's time limit for the Fetch tasks


TASKS: dict[str, Task] = {
    t.name: t
    for t in (
        Task("reach", "FetchReach-v4", "move the gripper to the red target"),
        Task("push", "FetchPush-v4", "push the black block to the red target"),
        Task("pick_and_place", "FetchPickAndPlace-v4", "pick up the black block and put it on the red target"),
        Task("slide", "FetchSlide-v4", "slide the black puck to the red target"),
    )
}
DEFAULT_TASKS = ("reach", "push", "pick_and_place")


def task(name: str) -> Task:
    if name not in TASKS:
        raise ValueError(f"unknown Fetch task {name!r}; known: {sorted(TASKS)}")
    return TASKS[name]


def parse_tasks(spec: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """ "reach,push" or a list -> validated task names ("all" = every task)."""
    names = [s.strip() for s in spec.split(",")] if isinstance(spec, str) else list(spec)
    if names == ["all"]:
        return tuple(TASKS)
    for n in names:
        task(n)
    return tuple(n for n in names if n)


@dataclasses.dataclass(frozen=True)
class Camera:
    """A free mujoco camera (metres, degrees)."""

    lookat: tuple[float, float, float] = (1.3, 0.75, 0.5)
    distance: float = 0.95
    azimuth: float = 150.0
    elevation: float = -50.0


MAIN_VIEW = "image"
VIEWS: dict[str, Camera] = {
    MAIN_VIEW: Camera(),
    "image_side": Camera(azimuth=90.0, elevation=-30.0, distance=1.0),
}


def parse_views(spec: str | list[str] | tuple[str, ...]) -> tuple[str, ...]:
    """ "image,image_side" or a list -> validated view names, the main view first."""
    names = tuple(s.strip() for s in spec.split(",") if s.strip()) if isinstance(spec, str) else tuple(spec)
    unknown = [n for n in names if n not in VIEWS]
    if unknown:
        raise ValueError(f"unknown Fetch views {unknown}; known: {sorted(VIEWS)}")
    if not names or names[0] != MAIN_VIEW or len(set(names)) != len(names):
        raise ValueError(f"Fetch views {list(names)}: expected {MAIN_VIEW!r} first, each view once")
    return names


class FetchEnv:
    """One Fetch task with image(s) + state observation; `close()` (or `with`) frees the renderer.

    `views`: the `VIEWS` rendered into each observation under their names; `camera` overrides the main one.
    """

    def __init__(
        self,
        task_name: str,
        *,
        image_size: int = 128,
        camera: Camera | None = None,
        views: tuple[str, ...] = (MAIN_VIEW,),
        goal_marker_size=0.035,
    ):
        import gymnasium as gym
        import gymnasium_robotics
        import mujoco

        gym.register_envs(gymnasium_robotics)
        self.task = task(task_name)
        self.image_size = int(image_size)
        self._env = gym.make(self.task.env_id, max_episode_steps=self.task.max_steps)
        self._u = self._env.unwrapped
        model = self._u.model
        target = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "target0")
        if target >= 0:
            model.site_size[target] = goal_marker_size  # 2 cm by default: a few pixels at 128 px
        self._renderer = mujoco.Renderer(model, self.image_size, self.image_size)
        self.views = parse_views(views)
        self._cams = {}
        for name in self.views:
            spec = camera if (camera is not None and name == MAIN_VIEW) else VIEWS[name]
            cam = mujoco.MjvCamera()
            cam.type = mujoco.mjtCamera.mjCAMERA_FREE
            cam.lookat[:] = spec.lookat
            cam.distance, cam.azimuth, cam.elevation = spec.distance, spec.azimuth, spec.elevation
            self._cams[name] = cam
        self._obs = None
        self.steps = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
            self._env.close()

    def render(self, view: str = MAIN_VIEW) -> np.ndarray:
        # Fetch moves the goal marker to the episode's goal only in its own render path: do it for ours too,
        # or every frame shows the marker at its model default (on the robot base) and the goal is invisible.
        if view not in self._cams:
            raise ValueError(f"view {view!r} is not rendered by this env; its views: {list(self._cams)}")
        self._u._render_callback()
        self._renderer.update_scene(self._u.data, camera=self._cams[view])
        return self._renderer.render().copy()

    def _state(self, obs: dict) -> np.ndarray:
        o = np.asarray(obs["observation"], np.float64)
        s = np.zeros(STATE_DIM, np.float32)
        s[0:3] = o[0:3]
        if self._u.has_object:
            s[3] = o[9] + o[10]
            s[4:7], s[7:10] = o[3:6], o[6:9]
        else:  # Reach: [grip_pos, gripper_state(2), grip_velp, gripper_vel]
            s[3] = o[3] + o[4]
        s[10:13] = obs["desired_goal"]
        return s

    def _observation(self, obs: dict) -> dict:
        out = {v: self.render(v) for v in self.views}
        out.update(state=self._state(obs), instruction=self.task.instruction)
        return out

    def reset(self, seed: int) -> dict:
        obs, _ = self._env.reset(seed=int(seed))
        self._obs, self.steps = obs, 0
        return self._observation(obs)

    def step(self, action) -> tuple[dict, bool]:
        """-> (observation, success now); actions are clipped to [-1, 1]."""
        a = np.clip(np.asarray(action, np.float64).reshape(-1), -1.0, 1.0)
        if a.shape != (ACTION_DIM,):
            raise ValueError(f"Fetch action: expected shape [{ACTION_DIM}] (dx, dy, dz, gripper), got {list(a.shape)}")
        obs, _, _, _, info = self._env.step(a)
        self._obs = obs
        self.steps += 1
        return self._observation(obs), bool(info.get("is_success", 0.0) > 0.5)

    def goal_marker(self) -> np.ndarray:
        """World position of the rendered goal marker (equals the goal after `render`)."""
        import mujoco

        site = mujoco.mj_name2id(self._u.model, mujoco.mjtObj.mjOBJ_SITE, "target0")
        return np.asarray(self._u.data.site_xpos[site], np.float32).copy()

    @property
    def done(self) -> bool:
        return self.steps >= self.task.max_steps

"""The simulated DIYRobot (MuJoCo), its five benchmark tasks and their scripted experts.

    scene.py     the MuJoCo model: compiled from urdf/diyrobot.urdf, plus servos, cameras, table, objects
    env.py       DIYRobotSim: reset(seed), read_state / read_images / send_targets (the executor's Robot)
    tasks/       one file per task: objects, seeded reset, physics success test, prompt, waypoint plan
    expert.py    ScriptedExpert / scripted_episode: waypoints -> PlaCo IK -> joint targets at the control rate
    render.py    offscreen cameras at the policy's image size (no shadows, no multisampling)
    recorder.py  video of a run, rendered and encoded off the control loop
    run.py       `kinrt-edge run --sim`
    collect.py   `kinrt-edge collect`: scripted demonstrations into a dataset folder
    evaluate.py  `kinrt-edge eval`: success per task, experts per task, router accuracy
    episode_pool.py  episodes in this process, a spawned process pool or on Ray (eval, the sim studies)

Importing this package picks the OpenGL backend (EGL, else OSMesa) before
mujoco loads, so rendering works headless.
"""

from kinrt_edge.sim.gl import choose_backend

choose_backend()  # before mujoco is imported anywhere below

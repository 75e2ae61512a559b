"""``kinrt-edge serve``: the edge runtime's policy behind openpi's websocket protocol or the DIYRobot's TCP one.
Torch- and MuJoCo-free, like the robot path; the robot's side of the link is kinrt_edge/runtime/remote_policy.py."""

"""The control loop composed in one process: exo_sim (or the serial bridge's partner, the
simulator) and joint_controller as two nodes on one executor, as ROS 2 composition does.

    ros2 run exo_bringup loop_container --ros-args --params-file loop.yaml

Each node keeps its own name, parameters (the params file's `exo_sim:` and
`joint_controller:` sections, or `-p exo_sim:mode:=realtime`-style overrides), topics,
services and diagnostics: from outside the graph is the same as with two processes, and the
recorder records the same messages. What changes is the path of a cycle: the state and the
command still cross the middleware, but inside one participant and one thread, so a cycle
costs no wake-up of another process and no inter-process transport.

A node-name remap (`-r __node:=...`) would rename both nodes and is refused.
"""

from __future__ import annotations

import sys

from exo_planning.spinning import run_nodes

#: The nodes of the loop, in creation order (the simulator first: it is the clock).
LOOP_NODES = ("exo_sim", "joint_controller")


def _refuse_node_remap(argv) -> None:
    if any(a.startswith("__node:=") or a.startswith("__name:=") for a in argv):
        raise SystemExit("loop_container: a node-name remap would rename both nodes; give per-node parameters instead")


def main(args=None) -> int:
    argv = sys.argv if args is None else args
    _refuse_node_remap(argv)
    from exo_control.controller_node import JointControllerNode
    from exo_sim.kernel import warm as warm_plant
    from exo_sim.sim_node import SimNode

    warm_plant()  # the plant's kernels load before the nodes are visible (the controller's load when it is built)
    # In LOOP_NODES order; a bad parameter of either (ValueError) is one line and status 2.
    return run_nodes(
        lambda: [SimNode(), JointControllerNode()],
        argv,
        program="loop_container",
        refused=(ValueError,),
        refused_status=2,
        freeze_gc=True,
    )


if __name__ == "__main__":
    sys.exit(main())

"""ROS 2 launch description of the whole system, for users with a full ROS 2 install.

    ros2 launch exo_bringup exo.launch.py controller:=fsmc gravity:=partial hardware:=sim \
        mode:=realtime seed:=0 bag_dir:=bag
    ros2 action send_goal /exo/execute_task exo_msgs/action/ExecuteTask "{task: drinking}" --feedback

The processes and their parameters come from exo_bringup.system.system_nodes, the same
description `exo run` starts, so the two ways cannot drift apart. Under launch the
simulator starts stepping by itself (autostart); `exo run` instead starts it after the
goal is accepted, so that task time zero is sim time zero.
"""

from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, ExecuteProcess, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node

from exo_bringup.system import SystemOptions, namespace_remaps, ros_args, system_nodes

ARGUMENTS = {
    "task": ("drinking", "task whose scene the simulator sets up"),
    "controller": ("fsmc", "pd | smc | fsmc"),
    "gravity": ("partial", "none | partial | full"),
    "hardware": ("sim", "sim | emulated | serial"),
    "port": ("", "serial port for hardware:=serial"),
    "mode": ("realtime", "lockstep | realtime (sim only)"),
    "seed": ("0", "seed of the simulator's uncertainties"),
    "bag_dir": ("", "record to this rosbag2 folder (empty: no recording)"),
    "user": ("", "user profile name"),
    "gui": ("false", "start the operator console"),
    "namespace": ("", "ROS namespace of the whole stack (empty: none)"),
}


def _ros_section(arguments: list) -> list:
    return ["--ros-args", *arguments] if arguments else []


def _nodes(context):
    value = {name: LaunchConfiguration(name).perform(context) for name in ARGUMENTS}
    options = SystemOptions(
        task=value["task"],
        controller=value["controller"],
        gravity=value["gravity"],
        hardware=value["hardware"],
        mode=value["mode"],
        port=value["port"],
        seed=int(value["seed"]),
        bag_dir=value["bag_dir"],
        user=value["user"],
        record=bool(value["bag_dir"]),
        gui=value["gui"].lower() in ("1", "true", "yes"),
        autostart_sim=True,
        namespace=value["namespace"],
    )
    actions = []
    for spec in system_nodes(options):
        if spec.is_node:
            actions.append(
                Node(
                    package=spec.package,
                    executable=spec.executable,
                    name=spec.name,
                    parameters=[spec.parameters],
                    # the namespace and the /clock remapping, as exo run gives them
                    arguments=[*spec.arguments, *_ros_section(namespace_remaps(spec.namespace))],
                    output="screen",
                )
            )
        else:
            from ament_index_python.packages import get_package_prefix

            exe = f"{get_package_prefix(spec.package)}/lib/{spec.package}/{spec.executable}"
            actions.append(ExecuteProcess(cmd=[exe, *ros_args(spec)], name=spec.name, output="screen"))
    return actions


def generate_launch_description():
    return LaunchDescription(
        [
            DeclareLaunchArgument(name, default_value=default, description=doc)
            for name, (default, doc) in ARGUMENTS.items()
        ]
        + [OpaqueFunction(function=_nodes)]
    )

# Example ROS 2 parameters for the agrl nodes: `ros2 run agrl_ros decision_node --ros-args --params-file
# config/agrl_params.yaml`, or `ros2 launch agrl_ros agrl.launch.py params_file:=config/agrl_params.yaml`.
# Keys match any namespace (/**/name); every parameter is listed by `ros2 param describe` and in docs/ros.md.
/**/decision_node:
  ros__parameters:
    scenario: lane-change            # refuse a policy for another task at start
    exploration: false               # greedy; `ros2 param set ... exploration true` switches it live
    metric: euclidean                # attribution-change metric when exploring
    publish_viewers: true            # attribution/image and scene/markers, only while someone subscribes
    # A simulator that publishes observations best effort (sensor-data QoS) is matched with this:
    # qos_overrides./agrl/observation.subscription.reliability: best_effort
/**/sim_bridge_node:
  ros__parameters:
    scenario: lane-change
    episodes: 3
    decision_timeout_s: 1.0
    env: '{"road_engine": "fast"}'   # scenario config overrides, as agrl's --env
/**/trainer_node:
  ros__parameters:
    scenario: lane-change
    method: agrl
    checkpoint_dir: agrl_checkpoints
    checkpoint_every: 1000
    settings: '{}'                   # training settings (TrainConfig fields), as agrl's --set

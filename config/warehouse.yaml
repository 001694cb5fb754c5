# Every parameter of the SCALE-COMM warehouse nodes with its default (scalecomm_ros/parameters.py;
# tests/ros/test_parameters.py keeps the two equal). Installed as
# share/scalecomm_ros/config/warehouse.yaml. Copy it, change what you need, and pass it to the
# nodes: scalecomm sim --ros-args --params-file warehouse.yaml (the agents likewise).
# 'live' parameters can change while a node runs (ros2 param set, or rclpy's parameter client);
# the others are read-only once the node started. A file that names a parameter no node has
# is refused at start-up.

# Every node (any namespace): the agents (node agent_<id>) and agent hosts (node
# agent_host_<first>_<last>) take these; the other nodes ignore them. A key like
# /**/agent_host_0_15 (or /fleet_a/agent_3) reaches one agent process only.
/**:
  ros__parameters:
    # TorchScript policy file; empty = the one in policy_dir that fits the sim (read-only)
    policy_path: ""
    # folder of policy files to pick from by layout ('' = policies/default_policy) (read-only)
    policy_dir: ""
    # lockstep (wait for the peers' t-1 messages) or realtime (read-only)
    mode: "lockstep"
    # how the policy file runs: torchscript, onnx (ONNX Runtime, its checked copy) or auto
    # (the faster as measured: onnx) (read-only)
    runtime: "auto"
    # continuous: the policy file's own wire (a unit vector, bits or nothing); token: a
    # unit-vector policy sends only its nearest prototype id (read-only)
    message_mode: "continuous"
    # realtime: peers silent this long [s] are masked out (live, 0.01..3600)
    peer_timeout: 5.0
    # lockstep: longest wait for a peer's previous-step message [s] (below the sim's
    # action_timeout, so the action still counts) (live, 0..3600)
    peer_wait: 10.0
    # longest wait for the action and latent links once granted [s] (read-only, 0..3600)
    discovery_timeout: 10.0
    # period of the claims that keep this process's robot ids [s] (read-only, 0.05..60)
    heartbeat: 0.5
    # fault injection: probability that a peer's latent message is lost (live, 0..1)
    latent_drop: 0.0
    # fault injection: delay added to every peer latent message [s] (live, 0..60)
    latent_delay: 0.0
    # seed of the fault injection (read-only, 0..2147483647)
    fault_seed: 0
    # a host decides for its robots together: it waits up to this long [s] after the first
    # observation of a step for the others (the sim sends them in one burst) (live, 0..1)
    batch_window: 0.01

# The sim of any fleet (it comes after /**, so its own mode wins over the agents').
/**/sim:
  ros__parameters:
    # scenario profile name or WarehouseConfig YAML ('' = the default world) (read-only)
    scenario: ""
    # layout preset name or YAML path ('' = the scenario's) (read-only)
    layout: ""
    # world seed of the first episode (episode n uses seed + n) (read-only, 0..2147483647)
    seed: 0
    # decision steps per episode (read-only, 1..2147483647)
    episode_steps: 300
    # episodes to run before the node exits (0 = run forever) (read-only, 0..2147483647)
    episodes: 1
    # lockstep (wait for every live agent) or realtime (fixed rate) (read-only)
    mode: "lockstep"
    # realtime mode: simulated seconds per wall second (live, 0.01..1000)
    real_time_factor: 1.0
    # lockstep: longest wait for a live agent's action [s] (live, 0.01..3600)
    action_timeout: 30.0
    # an agent process whose claims stop for this long loses its robot ids [s] (one on this
    # machine loses them at once when its process ends) (live, 0.1..3600)
    agent_timeout: 5.0
    # wall seconds to wait for the expected agents before step 0 [s] (read-only, 0.1..86400)
    startup_timeout: 60.0
    # agents to wait for before step 0 (-1 = every robot, 0 = none) (read-only, -1..65535)
    expected_agents: -1
    # write the episode's trajectories to this PNG at its end (read-only)
    trajectory_png: ""
    # before step 0, also wait until these nodes (comma-separated names, e.g. the launcher's
    # progress display and the recorder) follow sim/kpi and sim/status and every reader of both is
    # matched, so that none misses the final KPIs and status (read-only)
    report_readers: ""
    # also wait until a recorder follows every agent's action and the latent topic before step 0
    # (read-only)
    wait_for_recorder: false
    # publish the raw LaserScan of every robot (to topics with readers) (live)
    publish_scan: true
    # publish map, tf_static (latched) and, to topics with readers, fleet/markers, tf and
    # amr_<id>/odom (scalecomm_ros.fleet_viz) (read-only)
    publish_viz: true

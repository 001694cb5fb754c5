# Warehouse key performance indicators, published by the sim on /sim/kpi
# (reliable, transient local: a late subscriber gets the latest figures).
# Cumulative over the current episode unless said otherwise.

std_msgs/Header header        # stamp: sim time the figures were computed at
uint32 episode                # episode index since the sim started (0-based)
uint32 step                   # decision step within the episode
uint32 episode_length         # decision steps per episode (step / episode_length = progress)
uint16 num_agents             # robots in the world
uint16 live_agents            # agents with a publisher on their action topic
float32 deliveries            # tasks delivered so far (float: averaged KPIs reuse this message)
float32 unassigned_pct        # agent-steps without a task while open tasks waited / all agent-steps [%]
float32 mean_wait_steps       # mean steps from a task's arrival to its assignment
float32 mean_delivery_steps   # mean steps from a task's arrival to its drop-off
uint32 collisions             # robot-robot and robot-shelf contacts
uint32 conflicts              # claims lost because another robot chose the same task that step
uint32 tasks_expired          # open tasks cancelled after waiting longer than the world's patience
float32 distance_m            # total distance driven by all robots [m]
uint32 missed_actions         # actions that did not arrive in time and were counted as skip
float32 steps_per_s           # sim decision steps per wall-clock second, over the last second

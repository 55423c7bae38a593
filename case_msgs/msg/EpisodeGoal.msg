# The start of an episode (latched: TRANSIENT_LOCAL, depth 1, on `episode_goal`).
std_msgs/Header header
uint32 episode_id
# The task multiset, sorted (craft_sim.tasks.parse_tasks).
string[] tasks
# U_N: the last frame of an expert solution in this episode's own map (rgb8, 33 x 30).
sensor_msgs/Image goal_image
# PRIVILEGED: N, the length of that expert solution. Any use of it must be named as
# privileged in results.
uint32 expert_length

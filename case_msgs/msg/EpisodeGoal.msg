# The start of an episode (latched: TRANSIENT_LOCAL, depth 1, on `episode_goal`).
std_msgs/Header header
uint32 episode_id
# The episode's seed (ResetEpisode.seed, or the simulator's next one): its map is drawn
# from it. The policy names its reference map by it (reference_seed + seed; drawn apart
# from the episode's map), so an episode gets the same reference in any simulator.
int64 seed
# The task multiset, sorted (craft_sim.tasks.parse_tasks).
string[] tasks
# U_N: the last frame of an expert solution in this episode's own map (rgb8, 33 x 30).
sensor_msgs/Image goal_image
# PRIVILEGED: N, the length of that expert solution. Any use of it must be named as
# privileged in results.
uint32 expert_length

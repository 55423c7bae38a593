# The start of an episode (latched: TRANSIENT_LOCAL, depth 1, on `episode_goal`).
std_msgs/Header header
uint32 episode_id
# The episode's key (seed, index) (craft_sim.oneshot.episode): its seed (ResetEpisode.seed, or the
# simulator's next one) and its index under that seed (ResetEpisode.index). Its list and
# maps are drawn from the key's stream. The policy asks for the reference of key
# (reference_seed + seed, index) (the episode's own with reference_seed 0, as in batch
# evaluation), so an episode gets the same reference in any simulator.
int64 seed
uint32 index
# The task multiset, sorted (craft_sim.world.tasks.parse_tasks).
string[] tasks
# U_N: the last frame of an expert solution in this episode's own map (rgb8, 33 x 30).
sensor_msgs/Image goal_image
# PRIVILEGED: N, the length of that expert solution. Any use of it must be named as
# privileged in results.
uint32 expert_length

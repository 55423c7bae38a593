# The waypoint the policy used at step t (published by case_agent policy_node on
# `waypoint`, for recording): the index I it computed itself from the reference it holds.
# Progress modes oracle and reference (and the expert teacher): I = waypoint_index(t,
# n_estimate, T, k); latent: I = min(p + k, T) with p from the latent progress, and
# n_estimate 0 (no N is used).
std_msgs/Header header
uint32 episode_id
uint32 reference_id
uint32 t
# The N used for progress p / T = t / N (privileged when it is EpisodeGoal.expert_length);
# 0 in latent mode.
uint32 n_estimate
uint32 k
uint32 index
# R_I and R_T.
sensor_msgs/Image waypoint
sensor_msgs/Image reference_goal

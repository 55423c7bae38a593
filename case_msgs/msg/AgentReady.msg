# A policy is ready to play an episode (published by case_agent policy_node on
# `craft/agent_ready`, latched, once it holds the episode's reference and has prepared its
# controller for it). sim_node holds an episode's first observation until a ready naming
# that episode arrives (at most its agent_ready_timeout), so that step 0 is answered as
# fast as the others.
std_msgs/Header header
uint32 episode_id
# The header stamp of the EpisodeGoal this answers (a restarted simulator reuses episode
# ids, not stamps).
builtin_interfaces/Time goal_stamp

# The agent's current image U_t of one Craft World episode (published by craft_sim sim_node
# on `observation` after every reset and every accepted action).
std_msgs/Header header
uint32 episode_id
# Number of actions taken so far in this episode (0 right after the reset). An Action
# answering this observation carries the same step.
uint32 step
# True for the last observation of an episode (success or step limit): no action is
# expected for it.
bool done
# 33 rows x 30 columns, rgb8 (craft_sim.OBS_SHAPE).
sensor_msgs/Image image

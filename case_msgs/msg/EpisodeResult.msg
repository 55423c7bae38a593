# The end of an episode (on `episode_result`).
std_msgs/Header header
uint32 episode_id
bool success
# Actions taken.
uint32 steps
string[] tasks
# "success", "step_limit" or "reset" (a reset request ended it).
string reason

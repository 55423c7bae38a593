# An expert reference trajectory R_0..R_T of a task multiset in another (seeded) map.
std_msgs/Header header
# The episode this reference is for (set by the policy node when it publishes it on
# `craft/reference_trajectory`; 0 in a GetReference answer, which serves any episode).
uint32 episode_id
# Assigned by the reference server; 0 is never used. Valid until that server forgets it
# (restart or LRU eviction): GetWaypoint then answers ok=false.
uint32 reference_id
# The key of the episode it is the reference of: GetReference's seed (or the one the
# server drew for -1) and index.
int64 seed
uint32 index
string[] tasks
# T+1 frames R_0..R_T (rgb8, 33 x 30 each).
sensor_msgs/Image[] frames
# The T expert actions between them.
uint8[] actions

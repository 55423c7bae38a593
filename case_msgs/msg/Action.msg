# One action taken by the agent in Craft World (0 up, 1 right, 2 down, 3 left, 4 pickup,
# 5 drop), answering the Observation with the same episode_id and step.
std_msgs/Header header
uint32 episode_id
uint32 step
uint8 action

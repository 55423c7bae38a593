# One action taken by the agent in Craft World.
std_msgs/Header header
uint32 episode_id
uint32 step
uint8 action

# PRIVILEGED: the simulator's full state after `step` actions of episode `episode_id` (on
# `craft/state`, published by craft_sim sim_node just before that step's Observation, with
# the same header stamp, so that a reader pairs the two exactly even when a restarted
# simulator reuses episode ids), for the expert teacher and for recording. The map is the
# layout of craft_sim.World.to_layout.
std_msgs/Header header
uint32 episode_id
uint32 step
# The task multiset, sorted (craft_sim.world.tasks.parse_tasks).
string[] tasks
# How often each event of the rules happened so far: the rules' event names and counts,
# in the rules' order.
string[] event_names
uint32[] event_counts
# The agent's cell.
uint8 agent_row
uint8 agent_col
# The objects on the map, and the held one at the agent's cell: type names and cells
# (three lists of equal length).
string[] object_types
uint8[] object_rows
uint8[] object_cols
# The type name of the held object, "" when nothing is held.
string holding
float64 hunger

# Diagnostics counters of a node (on `<node>/counters`, latched, depth 1): what it served
# and what it rejected, by name.
std_msgs/Header header
string node
string[] names
uint64[] values
# The last rejection or warning, with its reason ("" if none yet).
string last_warning

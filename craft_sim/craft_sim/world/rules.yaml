# Craft World rules, as data (shared/craft_world_spec.md, Part 1 and Part 2).
# Read by craft_sim/world/rules.py; the world, the batched world, the renderer and the expert
# all take their behaviour from these tables, so a rule changes in exactly one place.

grid: {rows: 10, cols: 10}

# Order matters: it is the type index used everywhere (observations, codes, tables).
objects: [rock, hammer, tree, axe, bread, sticks, house, wheat]
pickupable: [hammer, axe, sticks]

actions: [up, right, down, left, pickup, drop]
moves:          # (d_row, d_col); row 0 is the top
  up: [-1, 0]
  right: [0, 1]
  down: [1, 0]
  left: [0, -1]

# Event counters, in this order (spec Part 2).
events: [tree_chopped, rock_broken, house_built, bread_made, bread_eaten]

# What moving into a cell does to each object in it, given what the agent holds.
# The first entry whose `object` matches and whose `holding` matches (absent = anything)
# applies. `block`: the move fails. `becomes`: the object turns into that type
# (null = removed). `hunger`: hunger is set to that value. `event`: counted.
# Objects without a matching entry are walked over with no effect.
interactions:
  - {object: tree, holding: axe, becomes: sticks, event: tree_chopped}
  - {object: tree, block: true}
  - {object: rock, holding: hammer, becomes: null, event: rock_broken}
  - {object: rock, block: true}
  - {object: bread, becomes: null, hunger: 0.0, event: bread_eaten}
  - {object: house, hunger: 0.0}
  - {object: sticks, holding: hammer, becomes: house, event: house_built}
  - {object: wheat, holding: axe, becomes: bread, event: bread_made}

# Skills: the event that proves each one, the objects it consumes (one per repeat) and
# the tools it needs (one suffices for any number of repeats).
skills:
  ChopTree:   {event: tree_chopped, consumes: {tree: 1}, tools: [axe]}
  ChopRock:   {event: rock_broken, consumes: {rock: 1}, tools: [hammer]}
  BuildHouse: {event: house_built, consumes: {sticks: 1}, tools: [hammer]}
  MakeBread:  {event: bread_made, consumes: {wheat: 1}, tools: [axe]}
  EatBread:   {event: bread_eaten, consumes: {bread: 1}, tools: []}

reset:
  num_objects: [15, 24]      # inclusive, drawn uniformly
  # Filling probabilities after one object of each type and the task minimums.
  fill_probabilities: {rock: 0.25, hammer: 0.0, tree: 0.25, axe: 0.0, bread: 0.1,
                       sticks: 0.2, house: 0.0, wheat: 0.2}
  hunger: 1.0

# Truncation: the first entry whose max_skills >= the task list's size.
step_limits:
  - {max_skills: 2, steps: 90}
  - {max_skills: 4, steps: 160}
  - {max_skills: 8, steps: 280}
  - {max_skills: 16, steps: 550}

# The 33x30x3 observation: each cell is a 3x3 block; each type owns one pixel (row, col)
# of the block with an RGB colour. Sprites in a cell add up, clipped at 255.
sprites:
  agent:  {pixel: [0, 0], rgb: [255, 0, 0]}
  rock:   {pixel: [0, 1], rgb: [211, 211, 211]}
  hammer: {pixel: [0, 2], rgb: [0, 204, 204]}
  tree:   {pixel: [1, 0], rgb: [34, 133, 34]}
  bread:  {pixel: [1, 1], rgb: [255, 215, 0]}
  wheat:  {pixel: [1, 2], rgb: [100, 215, 10]}
  sticks: {pixel: [2, 0], rgb: [160, 82, 45]}
  axe:    {pixel: [2, 1], rgb: [102, 102, 255]}
  house:  {pixel: [2, 2], rgb: [255, 52, 153]}
# Status row (block row 10): block (10, 0) blue = 255 * hunger; block (10, 1) white when
# anything is held. These are set, not added.
cell_pixels: 3

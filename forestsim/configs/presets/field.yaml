# The real forest the paper's drone flew (52 % clean flights against 91 % in its simulator),
# as world switches at plausible levels, laid over the policy's own world (its sensor
# realism and vehicle stay). Every switch is documented in forestsim.sim.config; these
# levels are judgement from forestry and the sensor's datasheet, not fitted to a forest.
forest:
  trunk_irregularity: 0.15       # real cross-sections are oval or bumpy by about ±10–15 %
  trunk_lean_deg: 5.0            # most stand trees lean under 5°: ≤ 17 cm at the 2 m plane
  cluster_prob: 0.1              # a minority of multi-stem trees in a mixed forest
  branch_prob: 0.2               # "a small number of low branches" (the paper) in a self-pruned stand
  shrubs_per_cell: [0, 3]        # shrubs "not very common" (the paper): about 60 per hectare
  terrain_grade: 0.08            # 8 % (4.6°): a forest hillside
  terrain_undulation_m: 0.4      # hummocks and hollows of a forest floor, ±0.4 m ...
  terrain_wavelength_m: 15.0     # ... over 15 m, so a crest can rise into the beam ahead
sensor:
  ground_returns: true           # a tilted scan plane meets the ground; the ground answers
  tilt_from_acceleration: true   # a multicopter tilts atan(a/g) to accelerate: 3.5° at 0.6 m/s²
  return_model: true             # thin or far targets return only sometimes (the A2)
  return_range_full_m: 6.0       # the A2M8 is rated to 12 m on white; dark bark returns less ...
  return_prob_at_max: 0.3        # ... so a wide target at 16 m answers 3 beams in 10
  return_ground_full_m: 3.0      # the ground, met at grazing incidence, answers weakly far off
estimate:
  preset: vio                    # the paper's drone flew on a RealSense T265's visual odometry

# The real forest the paper's drone flew (its flights: 13 of 25 clean), as world switches at
# plausible levels. Laid over the policy's own world (its sensor realism stays on); every
# switch is documented in forestsim.sim.config. One line of reason per level.
sensor:
  ground_returns: true           # a tilted scan plane meets the ground; the ground answers
  tilt_from_acceleration: true   # a multicopter tilts atan(a/g) to accelerate: 3.5° at 0.6 m/s²
forest:
  terrain_grade: 0.08            # 8 % (4.6°): a forest hillside the paper's site could have
  terrain_undulation_m: 0.4      # hummocks and hollows of a forest floor, ±0.4 m ...
  terrain_wavelength_m: 15.0     # ... over 15 m, so a crest can rise into the beam ahead

# Scene effects planner (cha_core.effects.EffectsConfig). Units: m, m/s, px.
# force: true keeps an effect everywhere, false drops it everywhere, null lets the planner decide.
effects:
  tight_fit_m: 0.02          # max canonical distance to the body below this: skin + collision projection
  overlap_distance_m: 0.03   # inner garment within this under an outer-garment vertex: layers overlap
  still_speed_mps: 0.05      # body and garment vertex speeds below this: static update, no inertia
  slow_speed_mps: 0.5        # body vertex speed below this: reduced solver budget
  iteration_scale: 0.25      # slow motion: max_iterations x this
  tolerance_scale: 4.0       # slow motion: solver tolerance x this
  view_margin_px: 32.0       # garment projecting outside the image + this margin: skipped
  projection_margin_m: 0.002 # cheap paths keep vertices this far outside the body
  force:
    separation: null
    cloth_dynamics: null
    inertia: null
    offscreen_simulation: null
    full_iterations: null

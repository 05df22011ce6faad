# Scene effects planner (cha_core.effects.EffectsConfig). Units: m, m/s, px.
# No slow-motion budget rule: measured, it saved nothing at ~0 error (cha_core/effects/planner.py).
# force: true keeps an effect everywhere, false drops it everywhere, null lets the planner decide.
effects:
  tight_fit_m: 0.02          # max canonical distance to the body below this: the garment counts as tight
  drape_tolerance_m: 0.0005  # tight garment carried cheaply while its last simulated step left the cheap path by less
  revalidate_frames: 4       # a cheaply carried garment is simulated again after this many frames (new measurement)
  overlap_distance_m: 0.03   # inner garment within this under an outer-garment vertex: layers overlap (canonical pose; posed: + the frame's reach)
  still_speed_mps: 0.05      # body and garment vertex speeds below this: static update, no inertia
  view_margin_px: 32.0       # garment projecting outside the image + this margin: skipped
  projection_margin_m: 0.002 # cheap paths keep vertices this far outside the body
  force:
    separation: null
    cloth_dynamics: null
    inertia: null
    offscreen_simulation: null

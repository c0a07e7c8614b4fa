# Run C15 of experiments/README.md (the learned M2 on slow-downs):
#   safeplatoon train --method m2 --seed K --config experiments/learner/c15.yaml --out DIR
mappo:
  preset: candidate
  observation: predecessor
  adv_norm_groups: component
train_mix:
  name: robust
  w_paper: 0.85
  w_brake: 0.0
  w_sine: 0.0
  w_hdv_accel: 0.0
  w_cruise: 0.15
  population_weights: {paper: 1.0}
  cruise_delta: [-10.0, 7.0]

# Run B10 of experiments/README.md (the learned M2 on slow-downs):
#   safeplatoon train --method m2 --seed K --config experiments/learner/b10.yaml --out DIR
mappo:
  preset: candidate
  observation: predecessor
  adv_norm_groups: component
train_mix:
  name: robust
  w_paper: 0.9
  w_brake: 0.0
  w_sine: 0.0
  w_hdv_accel: 0.0
  w_cruise: 0.1
  population_weights: {paper: 1.0}

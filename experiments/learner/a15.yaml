# Run A15 of experiments/README.md (the learned M2 on slow-downs):
#   safeplatoon train --method m2 --seed K --config experiments/learner/a15.yaml --out DIR
mappo:
  preset: candidate
  observation: predecessor
train_mix:
  name: robust
  w_paper: 0.85
  w_brake: 0.0
  w_sine: 0.0
  w_hdv_accel: 0.0
  w_cruise: 0.15
  population_weights: {paper: 1.0}

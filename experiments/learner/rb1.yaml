# Run RB1 of experiments/README.md (the learned M2 on slow-downs): run R with the residual's mean
# bounded at 1 m/s^2 (mappo.residual_bound; at k_s 0.23 the prior then settles within 4.3 m of its
# spacing rule behind a constant-speed predecessor), paper disturbance only:
#   safeplatoon train --method m2 --seed K --config experiments/learner/rb1.yaml --out DIR
mappo:
  preset: candidate
  observation: predecessor
  action: residual
  residual_bound: 1.0

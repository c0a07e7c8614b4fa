# Run R of experiments/README.md (the learned M2 on slow-downs): a residual action on the linear
# baseline's CTH-ACC law (mappo.action: residual, mappo.nominal at its defaults), paper disturbance only:
#   safeplatoon train --method m2 --seed K --config experiments/learner/r.yaml --out DIR
mappo:
  preset: candidate
  observation: predecessor
  action: residual

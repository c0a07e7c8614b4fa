"""The RL environment over the platoon: the batched multi-agent environment (:mod:`.env`), its
PettingZoo wrapper (:mod:`.pettingzoo_env`) and the robust training mix's draws (:mod:`.mixture`)."""

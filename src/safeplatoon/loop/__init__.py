"""The closed loop: what a CAV sees (:mod:`.view`, through the V2V filter :mod:`.observation`),
how it predicts its neighbours (:mod:`.prediction`), the controller protocol and the classical
controllers (:mod:`.controllers`), the one episode loop (:mod:`.rollout`) and its metrics
(:mod:`.metrics`)."""

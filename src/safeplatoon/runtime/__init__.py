"""What every long job runs on: atomic files and checked loads (:mod:`.io`), thread limits
(:mod:`.threads`), progress bars (:mod:`.progress`), seed streams (:mod:`.seeding`) and Ray
(:mod:`.distributed`). Knows nothing of platoons."""

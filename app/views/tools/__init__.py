"""Mouse tools of the slice views: :mod:`.base` (the protocol), the measurement tools
(:mod:`.ruler`, :mod:`.angle`, :mod:`.fiducials`) and prediction handles (:mod:`.handles`)."""

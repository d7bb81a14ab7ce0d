"""The anytime rule, free of ROS: what each stage costs (:class:`StageCostEstimator`), which
scale and last stage a deadline allows (:class:`ScaleStagePlanner`), one frame's run stage by
stage (:class:`AnytimeRun`), and a checkpoint's accuracy table that the scale policy plans by
(:mod:`.calibration`)."""

"""kf_estimator.nodes."""

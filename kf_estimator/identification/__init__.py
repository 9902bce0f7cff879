"""kf_estimator.identification."""

"""kf_estimator.tools."""

"""kf_estimator.demo."""

"""kf_estimator.identification.structures."""

# Unit variances: identity pose covariances, depth variance 1 (map units squared).
name: none

# Paper Eq. 2 in full: pose covariances Sigma_T and depth variances 1/p + (1/p)^2 e^T Sigma_T e.
name: marginal

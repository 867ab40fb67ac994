# Depth variances from P^-1 alone (ignores pose uncertainty); pose covariances are still Sigma_T.
name: depth_block

"""nerfslam: dense monocular SLAM with covariance-weighted neural radiance fields."""

__version__ = "0.1.0"

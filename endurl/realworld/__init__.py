"""Real trajectories → perturbation profile (docs/method.md §2.3): I-24 MOTION reader, car-following
filter, acceleration events, profile fit, real-vs-IDM acceleration histogram."""
from endurl.realworld.carfollowing import CarFollowingData, FilterConfig, car_following_data
from endurl.realworld.fit import fit_profile
from endurl.realworld.histogram import AccelHistogram, acceleration_histogram_figure, share_within
from endurl.realworld.i24 import Trajectory, TrajectoryFormatError, iter_documents, read_trajectories

__all__ = ["AccelHistogram", "CarFollowingData", "FilterConfig", "Trajectory", "TrajectoryFormatError",
           "acceleration_histogram_figure", "car_following_data", "fit_profile", "iter_documents",
           "read_trajectories", "share_within"]

"""Tables and plots of an experiment, rebuilt from its run folders: :func:`write_report`."""

from nerfslam.report.writer import write_report

__all__ = ["write_report"]

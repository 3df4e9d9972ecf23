"""Trackers that chain relative-pose measurements into in-hand pose changes."""

from fusion.trackers.base import BaseTracker, Tracker, exact_start
from fusion.trackers.dead_reckoning import DeadReckoning
from fusion.trackers.ekf import EKFTracker
from fusion.trackers.graph import FactorGraphTracker

__all__ = ["BaseTracker", "DeadReckoning", "EKFTracker", "FactorGraphTracker", "Tracker", "exact_start"]

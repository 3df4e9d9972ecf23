"""Importers: turn recordings (ROS bags, image folders) into the sequence store."""

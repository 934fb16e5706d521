"""Planners behind one interface: learned and rule-based."""

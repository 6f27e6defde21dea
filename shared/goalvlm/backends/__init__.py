"""Model backends behind the Detector and Reasoner interfaces (registry: make_detector / make_reasoner)."""

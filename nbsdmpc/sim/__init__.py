"""The closed loop, the PettingZoo environment and its policies."""

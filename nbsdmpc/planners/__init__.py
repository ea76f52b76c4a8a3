"""The Planner protocol and registry, the fleet of local MPCs, NBS-DMPC and the centralized NBS."""

"""The model both ends read: the vehicle file, the stall map, the occupancy message and
its signature, the seq state, the Bayesian map of stalls."""

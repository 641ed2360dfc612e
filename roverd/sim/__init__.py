"""roverd.sim"""

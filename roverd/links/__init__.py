"""roverd.links"""

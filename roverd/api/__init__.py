"""roverd.api"""

"""roverd.nodes"""

"""skytrace.geometry"""

"""skytrace.refine"""

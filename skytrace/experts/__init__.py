"""skytrace.experts"""

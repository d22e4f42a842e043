"""skytrace.eval"""

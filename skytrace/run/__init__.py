"""skytrace.run"""

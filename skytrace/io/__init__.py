"""skytrace.io"""

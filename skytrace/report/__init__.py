"""skytrace.report"""

"""skytrace.label"""

"""skytrace.models"""

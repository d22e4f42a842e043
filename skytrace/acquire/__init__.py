"""skytrace.acquire"""

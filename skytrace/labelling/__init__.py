"""skytrace.labelling"""

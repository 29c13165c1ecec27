"""onboard/detection"""

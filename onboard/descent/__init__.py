"""onboard/descent"""

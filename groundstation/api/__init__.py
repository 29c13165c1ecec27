"""groundstation/api"""

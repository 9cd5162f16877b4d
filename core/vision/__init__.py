"""core.vision"""

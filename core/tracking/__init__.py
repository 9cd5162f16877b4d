"""core.tracking"""

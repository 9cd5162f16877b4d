"""core.estimation"""

"""services/period"""

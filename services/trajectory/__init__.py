"""services/trajectory"""

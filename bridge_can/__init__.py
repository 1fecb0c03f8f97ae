"""bridge_can"""

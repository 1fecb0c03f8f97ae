"""services/phase"""

"""stubborn.data"""

"""stubborn.cli"""

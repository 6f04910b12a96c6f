"""stubborn.trainer"""

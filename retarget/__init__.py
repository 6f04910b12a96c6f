"""stubborn.retarget"""

"""stubborn.motionlib: the G1 model, the motion library schema, reading and writing."""

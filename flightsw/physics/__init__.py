"""flightsw.physics"""

"""flightsw.control"""

"""flightsw.ouq"""

"""flightsw.estimation"""

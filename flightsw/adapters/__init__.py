"""flightsw.adapters"""

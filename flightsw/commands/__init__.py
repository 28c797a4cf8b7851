"""flightsw.commands"""

"""advrl.geometry"""

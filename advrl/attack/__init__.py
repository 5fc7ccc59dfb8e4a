"""advrl.attack"""

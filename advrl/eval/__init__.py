"""advrl.eval"""

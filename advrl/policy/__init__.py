"""advrl.policy"""

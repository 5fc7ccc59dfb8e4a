"""advrl.config"""

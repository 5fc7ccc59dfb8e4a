"""advrl.io"""

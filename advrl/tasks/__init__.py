"""advrl.tasks"""

"""advrl.world_model"""

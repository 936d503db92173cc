"""contactjax.model"""

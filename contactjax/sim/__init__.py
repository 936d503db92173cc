"""contactjax.sim"""

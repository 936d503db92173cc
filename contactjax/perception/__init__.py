"""contactjax.perception"""

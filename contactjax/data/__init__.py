"""contactjax.data"""

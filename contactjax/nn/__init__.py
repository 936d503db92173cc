"""contactjax.nn"""

"""contactjax.eval"""

"""contactjax.render"""

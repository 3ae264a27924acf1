"""The MI Browser: rover -> sol -> stack pages over a product store (`browser.app.create_app`).

Reads the store and its catalog only; served by ``mitk browse --store STORE``.
"""

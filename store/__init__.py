"""The product store: folder layout, atomic writes, manifests, previews and the catalog.

``<store>/<rover>/sol<NNNN>/<stack_id>/`` holds a stack's products (`store.layout`), written
atomically and never silently changed (`store.atomic`, `store.manifest`); 8-bit previews for the
browser (`store.previews`); ``<store>/catalog.sqlite`` (or any SQLAlchemy URL) records products
and every stack's and sol's status (`store.catalog`). No Prefect here: tasks call these.
"""

"""The ground floor of ``sim``: what every other room may use and which uses nothing of ``sim``.

``errors`` (:class:`CdclError`, the one base of user errors), ``atomic`` (write-then-rename files and strict
JSON) and ``colors`` (the roles' and agents' colours, shared by the MuJoCo scene, the recording and the figures).
"""

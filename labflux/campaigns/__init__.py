"""Campaigns: several protocols run in order as one resumable unit, in one folder.

``spec`` (the campaign file), ``journal`` (the campaign's own record of its runs), ``runner``
(run, resume, dry run). ``labflux campaign run FILE`` and ``labflux.campaign(FILE)`` use it.
"""

"""Scanner bridge node.

Turns power tables and the scan plan into SCAN XML and RTC5 job files.
"""

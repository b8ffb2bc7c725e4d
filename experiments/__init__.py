"""bucketfill.experiments"""

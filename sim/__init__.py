"""bucketfill.sim"""
